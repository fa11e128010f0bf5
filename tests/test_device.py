"""pcnormal.runtime.device: the one device and precision resolver (inference, fast path,
training)."""

import ast
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from pcnormal.runtime import device as dv
from pcnormal.errors import InputError, PcnormalError

CPU, CUDA = torch.device("cpu"), torch.device("cuda")
PKG = Path(__file__).resolve().parents[1] / "pcnormal"

# The callers, by the keywords each passes (see pcnormal.runtime.device's docstring).
MODEL = {}                                            # inference.py, the plain model
FAST = {"fast": "inference"}                          # fastpath.InferenceFn
STEP = {"fast": "training"}                           # fastpath.TrainStep
TRAIN = {"fast": "training", "cpu_bf16": "amx"}       # the training loop (pcnormal.train)

AVX2 = frozenset({"avx", "avx2", "fma"})
AVX512_BF16 = AVX2 | {"avx512f", "avx512_bf16"}       # Zen 4, Cooper Lake: no AMX
AMX = AVX512_BF16 | {"amx_tile", "amx_bf16"}          # Sapphire Rapids

# (cpu flags, device, requested, caller) -> resolved; cuda rows: a GPU with bf16.
TABLE = [
    # "auto": bf16 only where the hardware has it, and then the caller's choice
    (AVX2, CPU, "auto", MODEL, "fp32"), (AVX2, CPU, "auto", FAST, "fp32"),
    (AVX2, CPU, "auto", STEP, "fp32"), (AVX2, CPU, "auto", TRAIN, "fp32"),
    (AVX512_BF16, CPU, "auto", MODEL, "bf16"), (AVX512_BF16, CPU, "auto", FAST, "fast"),
    (AVX512_BF16, CPU, "auto", STEP, "bf16"), (AVX512_BF16, CPU, "auto", TRAIN, "fp32"),
    (AMX, CPU, "auto", MODEL, "bf16"), (AMX, CPU, "auto", FAST, "fast"),
    (AMX, CPU, "auto", STEP, "bf16"), (AMX, CPU, "auto", TRAIN, "bf16"),
    (AVX2, CUDA, "auto", MODEL, "bf16"), (AVX2, CUDA, "auto", FAST, "fast"),
    (AVX2, CUDA, "auto", STEP, "bf16"), (AVX2, CUDA, "auto", TRAIN, "bf16"),
    (AMX, CPU, None, MODEL, "bf16"), (AVX2, CPU, None, FAST, "fp32"),
    # explicit precisions are kept, except that the plain model has no "mixed" / "fast"
    (AMX, CPU, "mixed", MODEL, "fp32"), (AMX, CPU, "fast", MODEL, "fp32"),
    (AVX2, CPU, "mixed", FAST, "mixed"), (AVX2, CPU, "fast", FAST, "fast"),
    (AVX2, CPU, "mixed", STEP, "mixed"), (AVX2, CPU, "bf16", STEP, "bf16"),
    (AVX2, CPU, "bf16", MODEL, "bf16"), (AVX2, CPU, "bf16", TRAIN, "bf16"),
    (AMX, CPU, "fp32", MODEL, "fp32"), (AMX, CPU, "fp32", FAST, "fp32"),
    (AMX, CPU, "fp32", TRAIN, "fp32"), (AMX, CPU, "BF16", FAST, "bf16"),
]


@pytest.fixture
def machine(monkeypatch):
    """Set this 'machine': its CPU flags, whether its GPU has bf16, torch's CPU dispatch level."""
    def set_(flags, cuda_bf16=True, capability="AVX2"):
        monkeypatch.setattr(dv, "cpu_flags", lambda: frozenset(flags))
        monkeypatch.setattr(torch.cuda, "is_bf16_supported", lambda *a, **k: cuda_bf16)
        monkeypatch.setattr(torch.backends.cpu, "get_cpu_capability", lambda: capability)
    return set_


@pytest.mark.parametrize("flags, dev, requested, kw, want", TABLE)
def test_the_precision_table(machine, flags, dev, requested, kw, want):
    machine(flags)
    assert dv.resolve_precision(requested, dev, **kw) == want


def test_the_old_names_give_the_table(machine):
    """inference.resolve_precision and fastpath.resolve_fast_precision are the resolver with
    their keywords."""
    from pcnormal import fastpath
    from pcnormal.estimators import inference

    assert inference.resolve_precision is dv.resolve_precision
    assert inference.resolve_device is dv.resolve_device
    assert inference.cpu_has_bf16 is dv.cpu_has_bf16
    for flags, dev, requested, kw, want in TABLE:
        machine(flags)
        if kw == FAST:
            assert fastpath.resolve_fast_precision(requested, dev) == want
            assert fastpath.resolve_fast_precision(requested, dev, "inference") == want
        elif kw == STEP:
            assert fastpath.resolve_fast_precision(requested, dev, "training") == want


def test_a_gpu_without_bf16_and_unknown_cpu_flags(machine):
    machine(AMX, cuda_bf16=False)
    assert [dv.resolve_precision("auto", CUDA, **kw) for kw in (MODEL, FAST, TRAIN)] == \
        ["fp32"] * 3
    # no /proc/cpuinfo (not Linux): torch's dispatch level for "any", nothing for "amx"
    machine((), capability="AMX_BF16")
    assert dv.cpu_has_bf16() and not dv.cpu_has_amx()
    assert dv.resolve_precision("auto", CPU, **FAST) == "fast"
    assert dv.resolve_precision("auto", CPU, **TRAIN) == "fp32"
    machine((), capability="AVX512")
    assert dv.resolve_precision("auto", CPU) == "fp32"


def test_unknown_precisions_and_keywords_are_refused(machine):
    machine(AVX2)
    for kw in (MODEL, FAST, STEP, TRAIN):
        with pytest.raises(PcnormalError, match="precision must be one of auto, fp32"):
            dv.resolve_precision("fp8", CPU, **kw)
    with pytest.raises(ValueError):
        dv.resolve_precision("auto", CPU, fast="eval")
    with pytest.raises(ValueError):
        dv.resolve_precision("auto", CPU, cpu_bf16="avx512")


def test_resolve_device(monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert dv.resolve_device("auto") == CPU and dv.resolve_device(None) == CPU
    assert dv.resolve_device("CPU") == CPU
    given = torch.device("cuda:3")
    assert dv.resolve_device(given) is given                   # a device is taken as it is
    for name in ("cuda", "cuda:1"):
        with pytest.raises(InputError, match="sees no CUDA GPU"):
            dv.resolve_device(name)
    for name in ("tpu", "mps"):
        with pytest.raises(InputError, match="device must be 'auto', 'cpu' or 'cuda"):
            dv.resolve_device(name)
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    assert dv.resolve_device("auto") == CUDA
    assert dv.resolve_device("cuda:1") == torch.device("cuda:1")
    with pytest.raises(InputError, match="device must be 'auto', 'cpu' or 'cuda"):
        dv.resolve_device("cudax")


def _imports(path: Path):
    """Every module ``path`` imports (module level or inside functions), relative names resolved
    against the package."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    pkg = ".".join(path.relative_to(PKG.parent).with_suffix("").parts[:-1])
    if path.name == "__init__.py":
        pkg = ".".join(path.relative_to(PKG.parent).parts[:-1])
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            yield from (a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = pkg.split(".")
            if node.level:
                base = base[:len(base) - node.level + 1]
                yield ".".join(base + ([node.module] if node.module else []))
            else:
                yield node.module


def test_imports_run_one_way():
    """inference → fastpath → device; neither fastpath nor device imports inference (no cycle),
    and device imports neither."""
    for path in sorted((PKG / "fastpath").glob("*.py")) + [PKG / "runtime" / "device.py"]:
        mods = set(_imports(path))
        assert not any(m.startswith("pcnormal.estimators.inference") for m in mods), (path, mods)
        if path.name == "device.py":
            assert not any(m.startswith("pcnormal.fastpath") for m in mods), mods
    assert "pcnormal.fastpath" in set(_imports(PKG / "estimators" / "inference.py"))


@pytest.mark.parametrize("module", ["pcnormal.fastpath.runner", "pcnormal.estimators.inference"])
def test_each_side_imports_alone_in_a_fresh_interpreter(module):
    run = subprocess.run([sys.executable, "-c", f"import {module}"], capture_output=True,
                         text=True, timeout=120)
    assert run.returncode == 0, run.stderr[-2000:]
