"""The network's measured speed on this machine, kept between runs to predict how long a job takes.

Every MambaH-Fit ``pcnormal estimate`` and every ``pcnormal info`` measure how many patches per
second the network ran at and store it in ``rates.json`` in the user cache folder
(:func:`pcnormal.runtime.cache.cache_dir`), one entry per :class:`RateKey`: the machine (CPU model
and the instruction-set flags that decide the arithmetic, or the GPU's name), the model (variant,
patch size and a fingerprint of its architecture), the requested precision, the threads, whether
the run was compiled, and the kind of job (:data:`JOBS`). Before a job, :func:`predict` turns the
stored rate into seconds; with none stored it uses :data:`DEFAULT_CPU_RATE`, a conservative guess,
and says so.

The kind of job is in the key because "auto" precision decides per job: on bf16 hardware it keeps
"fast" only if a check on the first patches a network call computes passes
(:mod:`pcnormal.fastpath.runner`). A whole-cloud run's large network phase runs at the points its
score picks, creases and fine detail. On a real noisy depth frame (PCL's
``table_scene_mug_stereo_textured``, 209k points) they failed it ("fast" 0.27° mean, 3.5° max off
fp32: "mixed") where 3,000 random query points passed it (0.03°, 0.19°), and the whole-cloud run's
network went at 40 patches/s against 51-62 in query runs. On clean clouds both kinds pass. A
whole-cloud job with only query runs measured is predicted at the slower of their rate and the
default where "auto" checks (bf16 hardware), else at their rate.

A rate counts patch-views (``--views 2`` runs each patch twice) from the second progress
callback of a network call to its last, so it is the steady throughput (patch building included,
loading, the precision check and compiling not); :func:`compile_seconds` are added for a
compiled job. Each new measurement is merged with the stored one as ``patches = old / 2 + new`` and
``seconds = old / 2 + new`` (recent and long runs weigh most).

The cache is an optimisation only: a missing, unreadable or corrupt file reads as empty, and a
failure to write is ignored, so the cache can never stop a run.
"""
from __future__ import annotations

import dataclasses
import json
import math
import os
import platform
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Optional

from ..runtime.cache import cache_dir

__all__ = ["RateKey", "Rate", "RateMeter", "DEFAULT_CPU_RATE", "COMPILE_SECONDS",
           "COMPILE_SECONDS_CACHED", "compile_seconds", "with_compile", "JOBS",
           "MIN_CPU_SHARE", "cpu_model", "machine", "model_fingerprint", "network_key",
           "rates_path", "load", "record", "lookup", "predict", "parse_seconds"]

RATES_FILE = "rates.json"
FORMAT = "pcnormal-rates"
FORMAT_VERSION = 2
#: The kinds of job whose rates are kept apart: the network at query points or at every point
#: (``--quality exact``, ``pcnormal info``), and the whole-cloud plan's network phases.
JOBS = ("points", "whole-cloud")
#: Patches/s assumed on a CPU before any has been measured, by the arithmetic ``auto`` runs
#: there: below every rate measured for the fast path (docs/measurements.md: Ours-L at N = 700
#: ran 43-108 patches/s with bf16 and 43-49 in fp32 on two or one cores), so that the first
#: prediction errs long.
DEFAULT_CPU_RATE = {"bf16": 40.0, "fp32": 20.0}
#: Seconds ``torch.compile`` adds to a compiled CPU job, the first time on a machine (25-35 s on
#: one thread of the Intel machine, 56 s on the AVX2 one; about 50 s for "fast" on the AMD EPYC
#: with bf16), and once the configuration's graph is in the cache (10-13 s on the AMD EPYC,
#: about 9 s more than an eager first call; :func:`pcnormal.estimators.inference.
#: compile_min_queries`); nothing where it compiled in this process already.
COMPILE_SECONDS = 45.0
COMPILE_SECONDS_CACHED = 12.0
#: A CPU run whose process got less than this share of its threads' CPU time while the network
#: ran shared the machine with other work: its rate is not recorded (RateMeter.loaded).
MIN_CPU_SHARE = 0.7
#: A network call is measured only over at least this many patch-views and seconds (its first
#: batch not counted): over a second or so a few batches, one slow one among them, would set
#: the rate that later time budgets are converted at.
MIN_SAMPLE_PATCHES = 32
MIN_SAMPLE_SECONDS = 2.0
#: The instruction-set flags that change the network's arithmetic (bf16, vector width).
KEY_FLAGS = ("avx2", "avx512f", "avx512_bf16", "amx_bf16", "amx_tile", "amx_int8")


def model_fingerprint(config: dict) -> str:
    """:func:`pcnormal.models.config.model_fingerprint` (imported when asked: it brings torch)."""
    from ..models.config import model_fingerprint as fingerprint

    return fingerprint(config)


def cpu_model() -> str:
    """The CPU's name (``model name`` in /proc/cpuinfo, else :func:`platform.processor`)."""
    try:
        with open("/proc/cpuinfo", encoding="ascii", errors="replace") as fh:
            for line in fh:
                if line.startswith(("model name", "Hardware", "cpu model")):
                    name = " ".join(line.split(":", 1)[1].split())
                    if name:
                        return name
    except OSError:
        pass
    return platform.processor() or platform.machine() or "unknown CPU"


def key_flags() -> list[str]:
    """Those of :data:`KEY_FLAGS` this CPU has, in that order."""
    from ..runtime.threads import cpu_flags

    have = cpu_flags()
    return [f for f in KEY_FLAGS if f in have]


def machine(device_type: str = "cpu", device_name: Optional[str] = None) -> str:
    """This machine as a rate key sees it: ``cpu ARCH MODEL [FLAGS]`` or ``cuda GPU-NAME``."""
    if device_type != "cpu":
        return f"{device_type} {device_name or 'unknown'}"
    return f"cpu {platform.machine()} {cpu_model()} [{' '.join(key_flags())}]"


@dataclass(frozen=True)
class RateKey:
    """What a network rate depends on."""

    machine: str
    model: str
    precision: str      # as requested ("auto", "fp32", ...): auto resolves the same way here
    threads: int
    compiled: bool
    job: str = "points"     # one of JOBS

    def text(self) -> str:
        return (f"{self.machine} | {self.model} | {self.precision} | {self.threads} threads | "
                f"{'compiled' if self.compiled else 'eager'} | {self.job}")


@dataclass(frozen=True)
class Rate:
    """A rate to predict with: measured (``key``: the one it was stored under) or the documented
    default (``key``: the job it is a guess for)."""

    patches_per_s: float
    measured: bool
    key: Optional[RateKey] = None


def network_key(device: str = "auto", precision: str = "auto", threads: Optional[int] = None,
                model: Optional[str] = None, weights=None, compiled: bool = False,
                device_obj=None, job: str = "points") -> Optional[RateKey]:
    """The :class:`RateKey` of a MambaH-Fit run with these options (as ``pcnormal estimate``
    takes them; ``job`` one of :data:`JOBS`), or None when they do not describe a runnable job
    (no weights, no such device, an unreadable file): the run itself then says what is wrong."""
    if job not in JOBS:
        raise ValueError(f"job must be one of {JOBS}, not {job!r}")
    from ..errors import PcnormalError
    from .inference import resolve_device
    from ..models import read_weights_metadata
    from ..shipped import resolve_weights
    from ..runtime.threads import network_threads

    try:
        dev = device_obj if device_obj is not None else resolve_device(device)
        path = resolve_weights(model or "ours-l", weights)
        config = read_weights_metadata(path)["config"]
        name = None
        if dev.type == "cuda":
            import torch

            name = torch.cuda.get_device_name(dev)
    except (PcnormalError, OSError, RuntimeError, ValueError):
        return None
    t = int(threads) if threads is not None else network_threads()
    return RateKey(machine(dev.type, name), model_fingerprint(config),
                   str(precision or "auto").lower(), t, bool(compiled and dev.type == "cpu"),
                   job)


def rates_path() -> Path:
    return cache_dir() / RATES_FILE


def _entry_key(entry) -> Optional[RateKey]:
    """The :class:`RateKey` an entry was stored under; None for a malformed one or one of an
    earlier format (without the kind of job: "auto" rates of both kinds merged)."""
    try:
        key = RateKey(str(entry["machine"]), str(entry["model"]), str(entry["precision"]),
                      int(entry["threads"]), bool(entry["compiled"]), str(entry["job"]))
    except (KeyError, TypeError, ValueError):
        return None
    return key if key.job in JOBS else None


def _valid(text, entry) -> bool:
    """Whether ``entry`` is a usable measurement stored under its own key's ``text``."""
    try:
        p, s = float(entry["patches"]), float(entry["seconds"])
        ok = math.isfinite(p) and math.isfinite(s) and p > 0 and s > 0
    except (KeyError, TypeError, ValueError):
        return False
    key = _entry_key(entry) if ok else None
    return key is not None and text == key.text()


def load() -> dict:
    """The stored entries, ``{key text: {"machine", "model", "precision", "threads", "compiled",
    "job", "patches", "seconds", "updated"}}``; empty when the file is missing or unusable, and
    without the entries that are malformed or of an earlier format (the next write drops them)."""
    try:
        data = json.loads(rates_path().read_text(encoding="utf-8"))
        entries = data["rates"] if data.get("format") == FORMAT else {}
        return {k: v for k, v in entries.items() if _valid(k, v)}
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        return {}


def record(key: RateKey, patches: float, seconds: float) -> bool:
    """Merge a measurement (``patches`` patch-views in ``seconds``) into the stored rate of
    ``key``; True when it was written. Never raises for the cache's sake."""
    if not (patches >= MIN_SAMPLE_PATCHES and seconds >= MIN_SAMPLE_SECONDS
            and math.isfinite(patches / seconds)):
        return False
    entries = load()
    old = entries.get(key.text(), {"patches": 0.0, "seconds": 0.0})
    entries[key.text()] = {
        **dataclasses.asdict(key),
        "patches": round(float(old["patches"]) / 2 + patches, 3),
        "seconds": round(float(old["seconds"]) / 2 + seconds, 4),
        "updated": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    }
    path = rates_path()
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp.write_text(json.dumps({"format": FORMAT, "version": FORMAT_VERSION,
                                   "rates": entries}, indent=1, sort_keys=True) + "\n",
                       encoding="utf-8")
        os.replace(tmp, path)
        return True
    except OSError:
        try:
            tmp.unlink()
        except OSError:
            pass
        return False


def lookup(key: RateKey) -> Optional[Rate]:
    """The stored rate for ``key``; failing that, for the same job eager instead of compiled,
    then with the most threads below ``key``'s (each slower, so the prediction errs long). A
    whole-cloud job with nothing of its kind stored: the query runs' rate (:func:`_from_points`)."""
    entries = load()
    found = _lookup(entries, key)
    if found is None and key.job == "whole-cloud":
        found = _from_points(_lookup(entries, dataclasses.replace(key, job="points")), key)
    return found


def _lookup(entries: dict, key: RateKey) -> Optional[Rate]:
    tries = [key] + ([dataclasses.replace(key, compiled=False)] if key.compiled else [])
    for k in tries:
        e = entries.get(k.text())
        if e is not None:
            return Rate(float(e["patches"]) / float(e["seconds"]), True, k)
    fewer = []
    for e in entries.values():
        k = _entry_key(e)
        same = (k.machine, k.model, k.precision, k.job) == \
            (key.machine, key.model, key.precision, key.job)
        if same and k.threads < key.threads and (k.compiled == key.compiled or not k.compiled):
            fewer.append((k.threads, k.compiled == key.compiled, k, e))
    if fewer:
        _, _, k, e = max(fewer, key=lambda t: (t[0], t[1]))
        return Rate(float(e["patches"]) / float(e["seconds"]), True, k)
    return None


def _from_points(points: Optional[Rate], key: RateKey) -> Optional[Rate]:
    """A whole-cloud job's rate from a query runs' one: that rate where both kinds run the same
    arithmetic (a precision given, or a CPU without bf16, where "auto" is fp32 and checks
    nothing) or where it is below the default's (a slow machine); else None (the default,
    slower than what query runs measured, since "auto" may pick a slower precision for a
    whole-cloud job: see the module's notes)."""
    if points is None:
        return None
    if key.precision != "auto" or not _auto_checks(key):
        return points
    guess = default_rate(key)
    return None if guess is not None and points.patches_per_s > guess.patches_per_s else points


def _auto_checks(key: RateKey) -> bool:
    """Whether "auto" precision decides per job under ``key``: a check of "fast" on bf16
    hardware (a bf16 CPU; any GPU, to err long)."""
    if not key.machine.startswith("cpu "):
        return True
    from .inference import cpu_has_bf16

    return cpu_has_bf16()


def default_rate(key: RateKey) -> Optional[Rate]:
    """:data:`DEFAULT_CPU_RATE` for the arithmetic ``key``'s precision runs on this CPU; None
    for a GPU (no guess worth a warning)."""
    if not key.machine.startswith("cpu "):
        return None
    from .inference import cpu_has_bf16

    bf16 = key.precision != "fp32" and cpu_has_bf16()
    return Rate(DEFAULT_CPU_RATE["bf16" if bf16 else "fp32"], False, key)


def predict(key: RateKey, patches: float) -> tuple[Optional[float], Optional[Rate]]:
    """Predicted seconds for ``patches`` patch-views under ``key`` and the rate used: the stored
    one (:func:`lookup`), else the default; (None, None) on a GPU with nothing measured."""
    rate = lookup(key) or default_rate(key)
    if rate is None:
        return None, None
    return patches / rate.patches_per_s + compile_seconds(key), rate


def compile_seconds(key: RateKey) -> float:
    """What compiling adds to a job of ``key``: 0 for an eager one or where its graph compiled in
    this process, :data:`COMPILE_SECONDS_CACHED` where the inductor cache holds it, else
    :data:`COMPILE_SECONDS`."""
    if not key.compiled:
        return 0.0
    from .inference import compile_state

    return {"process": 0.0, "cached": COMPILE_SECONDS_CACHED,
            "cold": COMPILE_SECONDS}[compile_state(key.model, key.precision)]


def with_compile(key: Optional[RateKey], patches: float) -> Optional[RateKey]:
    """``key`` filed as compiled exactly when a CPU call over ``patches`` queries (patches, not
    patch-views: views do not change what compiles) compiles
    (:func:`pcnormal.estimators.inference.will_compile`); None stays None."""
    if key is None:
        return None
    from .inference import will_compile

    compiled = key.machine.startswith("cpu ") and will_compile(key.model, key.precision, patches)
    return dataclasses.replace(key, compiled=compiled)


_UNITS = {"": 1.0, "s": 1.0, "sec": 1.0, "m": 60.0, "min": 60.0, "h": 3600.0}


def parse_seconds(value) -> float:
    """Seconds in a duration: a number of seconds (``90``, ``1.5``), a number with a unit
    (``90s``, ``2m``, ``2min``, ``1h``) or a sum of them (``1h30m``, ``2m30s``); ``0``, ``none``
    and ``off`` are 0. A one-line :class:`pcnormal.errors.PcnormalError` for anything else
    (negative, not finite, no number)."""
    import re

    from ..errors import PcnormalError

    if isinstance(value, (int, float)) and not isinstance(value, bool):
        seconds = float(value)
    else:
        text = str(value).strip().lower().replace(" ", "")
        if text in ("none", "off"):
            return 0.0
        parts = re.findall(r"(\d+(?:\.\d*)?|\.\d+)(h|min|m|sec|s)?", text)
        whole = "".join(num + unit for num, unit in parts)
        if not parts or whole != text or (len(parts) > 1 and not all(u for _, u in parts)):
            raise PcnormalError(f"{value!r} is not a duration: give seconds (90) or a number "
                                f"with a unit s, m or h (90s, 2m, 1h, 1h30m)")
        seconds = sum(float(num) * _UNITS[unit] for num, unit in parts)
    if not math.isfinite(seconds) or seconds < 0:
        raise PcnormalError(f"{value!r} is not a duration: it must be 0 or more seconds")
    return seconds


ProgressFn = Callable[[int], None]


class RateMeter:
    """Times network calls through their progress callbacks, then records their rates.

    Wrap the progress callable of a plain run with :meth:`progress`, or the ``phase`` callable of
    a whole-cloud run with :meth:`phase` (its network phases, not ``calibrate``, which also loads
    the model and checks its precision). The wrapped callables pass every call on.
    """

    NETWORK_PHASES = ("network", "refine", "budget")

    def __init__(self, views: int = 1, device_type: str = "cpu",
                 clock: Callable[[], float] = time.perf_counter,
                 cpu_clock: Callable[[], float] = time.process_time,
                 key: Optional[RateKey] = None):
        self.views = int(views)
        self.device_type = device_type
        self.key = key          # the job's: whether a call compiles depends on its model
        self._clock = clock
        self._cpu_clock = cpu_clock
        self._streams: list[dict] = []

    def progress(self, inner: Optional[ProgressFn], total: int) -> ProgressFn:
        """A progress callable for one network call over ``total`` queries."""
        s = {"total": int(total), "n": 0, "t0": None, "t1": None, "c0": None, "c1": None,
             "compiled": self._compiles(int(total))}
        self._streams.append(s)

        def tick(n: int) -> None:
            now, cpu = self._clock(), self._cpu_clock()
            if s["t0"] is None:
                s["t0"], s["c0"] = now, cpu
            else:
                s["n"] += n
            s["t1"], s["c1"] = now, cpu
            if inner is not None:
                inner(n)
        return tick

    def phase(self, inner_phase):
        def phase(name: str, total: int):
            inner = inner_phase(name, total) if inner_phase is not None else None
            return self.progress(inner, total) if name in self.NETWORK_PHASES else inner
        return phase

    def _compiles(self, total: int) -> bool:
        """Whether the network call over ``total`` queries now starting compiles: decided as
        the call decides it (:func:`pcnormal.estimators.inference.will_compile`), before it
        runs, since a call that compiles makes later ones cheaper to compile."""
        if self.device_type != "cpu":
            return False
        from .inference import will_compile

        key = self.key                  # none: the model is unknown, so the cold rule
        return will_compile(key and key.model, key.precision if key else "auto", total)

    def samples(self) -> dict[bool, tuple[float, float]]:
        """``{compiled: (patch-views, seconds)}`` over the measured calls."""
        out: dict[bool, tuple[float, float]] = {}
        for s in self._streams:
            if s["t0"] is None or s["n"] == 0:
                continue
            compiled = s["compiled"]
            p, t = out.get(compiled, (0.0, 0.0))
            out[compiled] = (p + s["n"] * self.views, t + s["t1"] - s["t0"])
        return out

    def cpu_share(self) -> Optional[float]:
        """CPU seconds this process spent per second of the measured calls (about the threads
        it ran on when it had its cores to itself), or None before any was measured."""
        timed = [s for s in self._streams if s["t0"] is not None and s["n"] > 0]
        wall = sum(s["t1"] - s["t0"] for s in timed)
        if not timed or wall <= 0:
            return None
        return sum(s["c1"] - s["c0"] for s in timed) / wall

    def loaded(self, threads: int) -> bool:
        """Whether the calls ran on a CPU shared with other work: this process got less than
        :data:`MIN_CPU_SHARE` of the ``threads`` it asked for."""
        share = self.cpu_share()
        return (self.device_type == "cpu" and share is not None
                and share < MIN_CPU_SHARE * max(1, int(threads)))

    def record(self, key: Optional[RateKey]) -> None:
        """Store the measured rates under ``key`` (its ``compiled`` set per call), unless the
        CPU was shared with other work (:meth:`loaded`): a rate measured then is not this
        machine's, and stored it would make the next time budget buy too few patches."""
        if key is None or self.loaded(key.threads):
            return
        for compiled, (patches, seconds) in self.samples().items():
            record(dataclasses.replace(key, compiled=compiled), patches, seconds)
