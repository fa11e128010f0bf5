"""Plumbing shared by every stage: cache folder, cores, device and precision, heap, progress, logs.

- :mod:`.cache`: the user cache folder;
- :mod:`.threads`: the cores other jobs leave free, the CPU's flags;
- :mod:`.device`: the one device and precision resolver;
- :mod:`.heap`: glibc's heap policy (trim, or keep freed pages);
- :mod:`.progress`: progress on stderr (bars, phase lines, or nothing);
- :mod:`.runlog`: a training run's ``log.jsonl`` and its curve;
- :mod:`.parallel`: data-parallel ranks forked on one machine (gloo), summed gradients.

Nothing here imports another part of pcnormal but :mod:`pcnormal.errors`; nothing is
re-exported: import from the module.
"""
