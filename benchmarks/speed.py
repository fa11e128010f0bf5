"""Throughput of MambaH-Fit on this machine: the plain reference vs the fast path, side by side.

    python benchmarks/speed.py --quick          # ~3 min: Ours-L and Ours, N = 700, the
                                                # precisions --precision auto can pick here
    python benchmarks/speed.py                  # more batch sizes, fp32 and bf16, part-wise compile
    python benchmarks/speed.py --json out.json  # also write the result dict

What is measured (every number in one run, so ratios hold even when the machine is shared):

- inference patches/s: the **reference** (the model as written, eager fp32, sequential scan
  ``scan="ref"``; :func:`pcnormal.fastpath.reference_model`), the eager fast path
  (:class:`pcnormal.fastpath.FastMambaHFit`, BN folded) and the fast path as used by
  ``pcnormal estimate`` (:func:`pcnormal.fastpath.make_inference_fn`: bf16 autocast where the CPU
  has AMX, ``torch.compile``, micro-batches), in fp32 and bf16;
- training-step patches/s (forward + loss + backward + Adam step): the reference (eager fp32,
  sequential scan) and :func:`pcnormal.fastpath.make_train_step` (compiled, bf16 where available);
- wall time and process CPU time: CPU-s per patch is the steadier figure on a shared machine;
- peak resident memory above the process baseline while each configuration runs (sampled);
- a time breakdown by part (patch extraction from the cloud, in-patch kNN, encoder = EncodeNet +
  conv_1, fusion = the three global-shift layers + conv_2/conv_3, decoder = code C + fitting R,
  PSSM, head), eager, for the reference and the fast path;
- accuracy of the fast path against the fp32 reference (mean / 99th-percentile angle) on patches
  of a real cloud (``--cloud``, default the dev benchmark's noisy bunny when present).

Library entry points: :func:`run_speed_benchmark` (returns a dict) and :func:`format_report`.
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import json
import os
import sys
import threading
import time
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Union

import numpy as np
import torch

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))          # benchmarks/_patches.py

from pcnormal import fastpath  # noqa: E402
from pcnormal.data.evaluate import angle_errors  # noqa: E402
from pcnormal.models import build_model, kernels, load_weights  # noqa: E402
from pcnormal.models.mambahfit import knn_indices  # noqa: E402

from _patches import synthetic_patches  # noqa: E402

__all__ = ["run_speed_benchmark", "format_report", "main"]

DEFAULT_CLOUD = "/work/data/devbench/fertility_noise_white_5.00e-02.xyz"


# ------------------------------------------------------------------------------------------------
# Measurement helpers
# ------------------------------------------------------------------------------------------------
def _rss_bytes() -> int:
    try:
        with open("/proc/self/statm") as fh:
            return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    except OSError:
        return 0


class _PeakRSS:
    """Samples the resident set size every ``dt`` s in a thread; ``peak - base`` in bytes."""

    def __init__(self, dt: float = 0.005):
        self.dt = dt
        self.base = self.peak = 0
        self._stop = threading.Event()

    def __enter__(self):
        self.base = self.peak = _rss_bytes()
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()
        return self

    def _run(self):
        while not self._stop.is_set():
            self.peak = max(self.peak, _rss_bytes())
            time.sleep(self.dt)

    def __exit__(self, *exc):
        self._stop.set()
        self._t.join()
        self.peak = max(self.peak, _rss_bytes())

    @property
    def extra_mb(self) -> float:
        return (self.peak - self.base) / 2 ** 20


def _timeit(fn, repeats: int, warmup: int = 1) -> Dict[str, float]:
    """Min wall and min CPU seconds of ``fn()`` over ``repeats`` runs after ``warmup`` runs."""
    for _ in range(warmup):
        fn()
    walls, cpus = [], []
    for _ in range(max(1, repeats)):
        w0, c0 = time.perf_counter(), time.process_time()
        fn()
        walls.append(time.perf_counter() - w0)
        cpus.append(time.process_time() - c0)
    return {"wall": min(walls), "cpu": min(cpus)}


def _cloud_patches(cloud: Optional[str], q: int, n: int, seed: int = 0):
    """(pos (q, N, 3) tensor, seconds per patch of extraction) from a real cloud, or None."""
    if not cloud or not Path(cloud).exists():
        return None, None
    from pcnormal.io import read
    from pcnormal.estimators.patches import build_index, extract_patches

    pts = read(cloud).points
    index = build_index(pts)
    rng = np.random.default_rng(seed)
    qi = rng.choice(len(pts), size=min(q, len(pts)), replace=False)
    t0 = time.process_time()
    pat = extract_patches(pts, index, qi, patch_size=n, workers=1)
    per = (time.process_time() - t0) / len(qi)
    return torch.from_numpy(pat.pos), per


@contextlib.contextmanager
def _threads(n: int):
    old = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(old)


def _calibrate(model, pos: torch.Tensor, steps: int = 3):
    """Random-init model → realistic BN statistics: train-mode forwards on real-looking patches."""
    model.train()
    old = [m.momentum for m in model.modules() if isinstance(m, torch.nn.BatchNorm1d)]
    for m in model.modules():
        if isinstance(m, torch.nn.BatchNorm1d):
            m.momentum = None          # cumulative average
    with torch.no_grad():
        for i in range(steps):
            model(pos[i::steps][:16])
    it = iter(old)
    for m in model.modules():
        if isinstance(m, torch.nn.BatchNorm1d):
            m.momentum = next(it)
    return model.eval()


# ------------------------------------------------------------------------------------------------
# Part-wise timing (eager)
# ------------------------------------------------------------------------------------------------
def _parts_reference(model, pos) -> Dict[str, float]:
    """Seconds per part of the reference forward (MambaHFit as written)."""
    from pcnormal.models.mambahfit import flat_index

    t = {}
    b, n, _ = pos.shape
    m, k = n // 4, model.cfg.knn

    def tick(name, t0):
        t[name] = t.get(name, 0.0) + time.perf_counter() - t0
        return time.perf_counter()

    t0 = time.perf_counter()
    knn = knn_indices(pos, k + 1)
    nbr = flat_index(knn[:, :, 1:], n)
    nbr_tok = flat_index(knn[:, :m, :k], n)
    t0 = tick("knn", t0)
    enc = model.encoder
    f = enc.conv_1(enc.encode_net(pos, nbr))
    t0 = tick("encoder", t0)
    f, g1 = enc.shift_1(f)
    f, _ = enc.shift_2(f, g1)
    f, _ = enc.shift_3(f)
    g = enc.conv_3(enc.conv_2(f))
    t0 = tick("fusion", t0)
    code = model.position_code(pos, nbr_tok, m, k)
    tt = model.fitting(code, g)
    t0 = tick("decoder", t0)
    tt = model.pssm(tt)
    t0 = tick("pssm", t0)
    f = model.head_feat(tt)
    w = model.weight_head(f)
    model.normal_head(f, w)
    tick("head", t0)
    return t


def _parts_fast(fast, pos) -> Dict[str, float]:
    """Seconds per part of the fast forward (FastMambaHFit, eager)."""
    t = {}
    b, n, _ = pos.shape
    k = fast.cfg.knn
    m = n // 4

    def tick(name, t0):
        t[name] = t.get(name, 0.0) + time.perf_counter() - t0
        return time.perf_counter()

    t0 = time.perf_counter()
    knn = fast._knn(pos, k + 1)
    off = (torch.arange(b) * n).view(b, 1, 1)
    nbr = (knn[:, :, 1:] + off).reshape(-1)
    t0 = tick("knn", t0)
    enc = fast.net.encoder
    x = pos
    for blk in enc.encode_net.blocks:
        x = fast._edgeconv(blk, x, pos, nbr, b, n, k)
    from pcnormal.fastpath import _lin_bn
    f = _lin_bn(x, enc.conv_1)
    t0 = tick("encoder", t0)
    f, g1 = fast._shift(enc.shift_1, f)
    f, _ = fast._shift(enc.shift_2, f, g1)
    f, _ = fast._shift(enc.shift_3, f)
    g = _lin_bn(_lin_bn(f, enc.conv_2), enc.conv_3)
    t0 = tick("fusion", t0)
    c = fast.fit_chunk or b
    tok = knn[:, :m, :k]
    ts = []
    for s0 in range(0, b, c):
        s1 = min(b, s0 + c)
        offc = (torch.arange(s1 - s0) * n).view(-1, 1, 1)
        ts.append(fast._fitting(pos[s0:s1], (tok[s0:s1] + offc).reshape(-1), g[s0:s1], s1 - s0,
                                m, k))
    tt = torch.cat(ts, 0)
    t0 = tick("decoder", t0)
    tt = fast._pssm(tt)
    t0 = tick("pssm", t0)
    fast._heads(tt)
    tick("head", t0)
    return t


def _breakdown(fn, repeats: int) -> Dict[str, float]:
    best: Dict[str, float] = {}
    fn()
    for _ in range(max(1, repeats)):
        for kname, v in fn().items():
            best[kname] = min(best.get(kname, float("inf")), v)
    return best


# ------------------------------------------------------------------------------------------------
# The benchmark
# ------------------------------------------------------------------------------------------------
def _angles(a: torch.Tensor, b: torch.Tensor) -> np.ndarray:
    return angle_errors(a.detach().cpu().numpy(), b.detach().cpu().numpy())


def run_speed_benchmark(variants: Sequence[str] = ("ours-l", "ours"), n: int = 700,
                        infer_batches: Sequence[int] = (8, 64),
                        train_batches: Sequence[int] = (16, 32),
                        precisions: Optional[Sequence[str]] = None,
                        threads: int = 2, repeats: int = 3, quick: bool = False,
                        compile: bool = True, cloud: Optional[str] = DEFAULT_CLOUD,
                        weights: Union[None, str, Sequence[str]] = None, ref_batch: int = 8,
                        micro_batch: int = fastpath.DEFAULT_MICRO_BATCH,
                        progress=None) -> Dict[str, Any]:
    """Measure; returns a JSON-serialisable dict (see the module docstring). ``weights``: a
    trained weights file, or several; each variant uses the one of its own kind, if any.
    ``precisions``: the fast path's precisions to time [default: all four; with ``quick``, those
    ``--precision auto`` can pick on this CPU]."""
    say = progress or (lambda msg: None)
    files = [weights] if isinstance(weights, (str, Path)) else list(weights or [])
    trained = {}
    for f in files:
        if Path(f).exists():
            trained.setdefault(_weights_variant(f), str(f))
    acc_n = 128
    bf16_hw = fastpath.resolve_fast_precision("auto", torch.device("cpu")) != "fp32"
    if quick:
        infer_batches, train_batches, repeats = (32,), (16,), 2
        ref_batch, acc_n = min(ref_batch, 4), 64
        if precisions is None:
            # What --precision auto can pick on this CPU: the bf16 modes where the hardware has
            # bf16 (AMX/AVX512-BF16), else fp32 alone (emulated bf16 is slower than fp32 there).
            precisions = ("mixed", "fast", "bf16") if bf16_hw else ("fp32",)
    known = tuple(p for p in fastpath.PRECISIONS if p != "auto")      # fp32, mixed, fast, bf16
    if precisions is None:
        precisions = known
    unknown = [p for p in precisions if p not in known]
    if unknown:
        raise ValueError(f"unknown precision(s) {unknown}: use fp32, mixed, fast, bf16")
    t_start = time.perf_counter()
    out: Dict[str, Any] = {
        "machine": {"threads": threads, "torch": torch.__version__,
                    "cpu_capability": str(torch.backends.cpu.get_cpu_capability()),
                    "bf16_hardware": bf16_hw, "cpp_kernels": kernels.available(),
                    "cpp_kernels_error": kernels.build_error(),
                    "loadavg": os.getloadavg()[0] if hasattr(os, "getloadavg") else None},
        "n": n, "quick": quick, "variants": {}}
    real, patch_s = _cloud_patches(cloud, 256, n)
    out["patch_extraction_cpu_s_per_patch"] = patch_s
    out["cloud"] = cloud if real is not None else None
    with _threads(threads):
        for variant in variants:
            say(f"{variant}: preparing")
            torch.manual_seed(0)
            if variant in trained:
                model = load_weights(trained[variant], variant=variant)
                model_src = trained[variant]
            else:
                model = build_model(variant, patch_size=n)
                calib = real if real is not None else synthetic_patches(48, n, seed=1)
                _calibrate(model, calib)
                model_src = "random init, BN statistics calibrated on real patches"
            model.eval()
            ref = fastpath.reference_model(model)
            res: Dict[str, Any] = {"model": model_src, "inference": [], "train": []}
            out["variants"][variant] = res
            bmax = max(list(infer_batches) + [ref_batch])
            pos_all = (real if real is not None and len(real) >= bmax
                       else synthetic_patches(bmax, n))

            # -- accuracy ---------------------------------------------------------------------
            acc_pos = (real if real is not None else synthetic_patches(acc_n, n, seed=7))[:acc_n]
            with torch.no_grad():
                nref = torch.cat([ref(acc_pos[i:i + 16])[0] for i in range(0, len(acc_pos), 16)])
            fn_acc = fastpath.make_inference_fn(model, precision="auto", compile=compile,
                                                micro_batch=micro_batch)
            t0 = time.perf_counter()
            nfast = fn_acc(acc_pos)
            compile_s = time.perf_counter() - t0
            ang = _angles(nfast, nref)
            res["accuracy"] = {"patches": int(len(acc_pos)), "precision": fn_acc.precision,
                               "compiled": fn_acc.compiled, "mean_deg": float(ang.mean()),
                               "p99_deg": float(np.percentile(ang, 99)),
                               "max_deg": float(ang.max()),
                               "source": "cloud" if real is not None else "synthetic"}
            res["inference_compile_s"] = round(compile_s, 1) if fn_acc.compiled else None
            res["inference_fallback"] = fn_acc.fallback_reason
            res["accuracy"]["precision_check"] = fn_acc.precision_check
            say(f"{variant}: accuracy {res['accuracy']['mean_deg']:.4f} deg mean, "
                f"compile {compile_s:.0f} s")
            res["accuracy_by_precision"] = {}
            for prec in precisions:                        # eager: the same maths as compiled
                fe = fastpath.make_inference_fn(model, precision=prec, compile=False,
                                                micro_batch=micro_batch)
                a = _angles(fe(acc_pos), nref)
                res["accuracy_by_precision"][prec] = {
                    "mean_deg": float(a.mean()), "p99_deg": float(np.percentile(a, 99)),
                    "max_deg": float(a.max())}

            # -- inference --------------------------------------------------------------------
            def measure(kind, impl, prec, b, fn, warmup=1, reps=None):
                """Time fn (b patches per call) and append a row to res[kind]."""
                with _PeakRSS() as mem:
                    tm = _timeit(fn, repeats if reps is None else reps, warmup)
                res[kind].append({"impl": impl, "precision": prec, "batch": b,
                                  "wall_s": tm["wall"], "cpu_s": tm["cpu"],
                                  "patches_per_s": b / tm["wall"],
                                  "patches_per_cpu_s": b / tm["cpu"],
                                  "peak_extra_mb": round(mem.extra_mb, 1)})
                say(f"{variant}: {kind} {impl} {prec} B={b}: {b / tm['wall']:.1f} patches/s")

            def add_inf(impl, prec, b, fn, warmup=1, reps=None):
                measure("inference", impl, prec, b, fn, warmup, reps)

            pr = pos_all[:ref_batch]
            with torch.no_grad():
                add_inf("reference", "fp32", ref_batch, lambda: ref(pr), warmup=0 if quick else 1,
                        reps=1 if quick else repeats)
            for prec in precisions:
                eager = fastpath.optimize_for_inference(model)
                eager.fit_chunk = 2
                ac = torch.autocast("cpu", torch.bfloat16,
                                    enabled=fastpath._apply_precision(eager, prec))
                for b in infer_batches:
                    pb = pos_all[:b]

                    def run_eager(pb=pb, ac=ac):
                        with torch.inference_mode(), ac:
                            eager(pb)
                    if not quick or not compile:
                        add_inf("fast-eager", prec, b, run_eager)
                    if compile:
                        fn = fn_acc if prec == fn_acc.precision else fastpath.make_inference_fn(
                            model, precision=prec, compile=True, micro_batch=micro_batch)
                        fn(pb[:micro_batch])                       # compile outside the timing
                        add_inf("fast-compiled" if fn.compiled else "fast-eager(fallback)",
                                prec, b, lambda pb=pb, fn=fn: fn(pb))

            # -- breakdown (eager) --------------------------------------------------------------
            pb = pos_all[:ref_batch]
            with torch.no_grad():
                res["breakdown_reference_s"] = _breakdown(lambda: _parts_reference(ref, pb), 1)
            fe = fastpath.optimize_for_inference(model)
            fe.fit_chunk = 2
            bprec = "bf16" if fn_acc.precision in ("mixed", "fast", "bf16") else "fp32"
            with torch.inference_mode(), torch.autocast("cpu", torch.bfloat16,
                                                        enabled=bprec == "bf16"):
                res["breakdown_fast_s"] = _breakdown(lambda: _parts_fast(fe, pb), repeats)
            res["breakdown_batch"] = ref_batch
            res["breakdown_fast_precision"] = bprec
            if patch_s is not None:
                res["breakdown_reference_s"]["patching"] = patch_s * ref_batch
                res["breakdown_fast_s"]["patching"] = patch_s * ref_batch

            # -- training -----------------------------------------------------------------------
            def add_train(impl, prec, b, step, pos, gt, warmup=1, reps=None):
                measure("train", impl, prec, b, lambda: step(pos, gt), warmup, reps)

            gt_all = torch.nn.functional.normalize(torch.randn(bmax, 3), dim=-1)
            ref_train = copy.deepcopy(ref).train()
            opt_r = torch.optim.Adam(ref_train.parameters(), lr=1e-6)

            def ref_step(pos, gt):
                opt_r.zero_grad(set_to_none=True)
                nn_, w = ref_train(pos)
                loss, _ = ref_train.loss(nn_, w, pos, gt)
                loss.backward()
                opt_r.step()
            tb = min(ref_batch, min(train_batches))
            add_train("reference", "fp32", tb, ref_step, pos_all[:tb], gt_all[:tb],
                      warmup=0 if quick else 1, reps=1 if quick else repeats)
            train_precs = (("bf16",) if quick
                           else tuple(p for p in precisions if p in ("fp32", "bf16")))
            if fn_acc.precision not in ("mixed", "fast", "bf16"):
                train_precs = ("fp32",)
            for prec in train_precs:
                for b in train_batches:
                    mt = copy.deepcopy(model).train()
                    opt = torch.optim.Adam(mt.parameters(), lr=1e-6)
                    step = fastpath.make_train_step(mt, opt, precision=prec, compile=compile)
                    pos_b = synthetic_patches(b, n, seed=3) if len(pos_all) < b else pos_all[:b]
                    gt_b = torch.nn.functional.normalize(torch.randn(b, 3), dim=-1)
                    t0 = time.perf_counter()
                    step(pos_b, gt_b)
                    first = time.perf_counter() - t0
                    impl = "fast-compiled" if step.compiled else "fast-eager"
                    add_train(impl, prec, b, step, pos_b, gt_b)
                    res["train"][-1]["first_step_s"] = round(first, 1)
            res["reference_params"] = sum(p.numel() for p in model.parameters())
    out["seconds"] = round(time.perf_counter() - t_start, 1)
    return out


def _weights_variant(path) -> Optional[str]:
    try:
        from pcnormal.models import read_weights_metadata

        return read_weights_metadata(path)["variant"]
    except Exception:  # noqa: BLE001
        return None


# ------------------------------------------------------------------------------------------------
# Report
# ------------------------------------------------------------------------------------------------
def format_report(r: Dict[str, Any]) -> str:
    """A plain-text report of :func:`run_speed_benchmark`'s result."""
    lines: List[str] = []
    mc = r["machine"]
    lines.append(f"MambaH-Fit speed, N = {r['n']}, {mc['threads']} threads, torch {mc['torch']}, "
                 f"{mc['cpu_capability']}, bf16 hardware: {mc['bf16_hardware']}, C++ kernels: "
                 f"{mc['cpp_kernels']}, load average {mc['loadavg']}")
    if r.get("patch_extraction_cpu_s_per_patch"):
        lines.append(f"patch extraction (cloud kNN + PCA, numpy): "
                     f"{1e3 * r['patch_extraction_cpu_s_per_patch']:.2f} CPU-ms/patch "
                     f"({r['cloud']})")
    for variant, res in r["variants"].items():
        lines.append("")
        lines.append(f"== {variant}  ({res['model']})")
        a = res["accuracy"]
        lines.append(f"accuracy vs fp32 reference ({a['patches']} {a['source']} patches, "
                     f"{a['precision']}, compiled={a['compiled']}): mean {a['mean_deg']:.4f} deg, "
                     f"p99 {a['p99_deg']:.4f} deg, max {a['max_deg']:.3f} deg")
        for prec, x in res.get("accuracy_by_precision", {}).items():
            lines.append(f"  {prec:<6} vs fp32 reference (eager): mean {x['mean_deg']:.4f} deg, "
                         f"p99 {x['p99_deg']:.4f} deg, max {x['max_deg']:.3f} deg")
        if a.get("precision_check"):
            c = a["precision_check"]
            lines.append(f"  auto's check of fast on {c['patches']} patches: mean "
                         f"{c['mean_deg']:.4f} deg, max {c['max_deg']:.3f} deg -> {c['chosen']}")
        if res.get("inference_compile_s") is not None:
            lines.append(f"inference compile (first micro-batch): {res['inference_compile_s']} s")
        if res.get("inference_fallback"):
            lines.append(f"inference compile failed, eager fallback: {res['inference_fallback']}")
        for kind in ("inference", "train"):
            rows = res[kind]
            if not rows:
                continue
            ref = next((x for x in rows if x["impl"] == "reference"), None)
            lines.append(f"{kind}:")
            lines.append(f"  {'impl':<22}{'prec':<6}{'B':>4}{'patches/s':>11}{'CPU-ms/patch':>14}"
                         f"{'x ref (wall)':>14}{'x ref (CPU)':>13}{'peak MB':>9}")
            for x in rows:
                rw = x["patches_per_s"] / ref["patches_per_s"] if ref else float("nan")
                rc = x["patches_per_cpu_s"] / ref["patches_per_cpu_s"] if ref else float("nan")
                extra = f"  (first step {x['first_step_s']} s)" if "first_step_s" in x else ""
                lines.append(f"  {x['impl']:<22}{x['precision']:<6}{x['batch']:>4}"
                             f"{x['patches_per_s']:>11.1f}{1e3 / x['patches_per_cpu_s']:>14.2f}"
                             f"{rw:>14.1f}{rc:>13.1f}{x['peak_extra_mb']:>9.0f}{extra}")
        for key, label in (("breakdown_reference_s", "reference fp32"),
                           ("breakdown_fast_s",
                            f"fast eager {res.get('breakdown_fast_precision')}")):
            bd = res.get(key)
            if not bd:
                continue
            b = res["breakdown_batch"]
            tot = sum(bd.values())
            order = ["patching", "knn", "encoder", "fusion", "decoder", "pssm", "head"]
            parts = "  ".join(f"{k} {1e3 * bd[k] / b:.2f}" for k in order if k in bd)
            lines.append(f"breakdown {label}, ms/patch (B={b}, total {1e3 * tot / b:.1f}): {parts}")
    lines.append("")
    lines.append(f"({r['seconds']} s in all)")
    return "\n".join(lines)


def main(argv: Optional[Sequence[str]] = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true",
                    help="one batch size; only the precisions --precision auto can pick on this "
                         "CPU: mixed/fast/bf16 with bf16 hardware, else fp32 (~3 min)")
    ap.add_argument("--precisions", default=None,
                    help="comma-separated fast-path precisions to time (fp32,mixed,fast,bf16)")
    ap.add_argument("--variants", default="ours-l,ours")
    ap.add_argument("--n", type=int, default=700)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--no-compile", action="store_true")
    ap.add_argument("--cloud", default=DEFAULT_CLOUD, help="real cloud for patches and accuracy")
    ap.add_argument("--weights", action="append", default=[],
                    help="trained weights, repeatable, one per variant "
                         "(else calibrated random init)")
    ap.add_argument("--json", default=None, help="also write the result dict here")
    args = ap.parse_args(argv)
    r = run_speed_benchmark(variants=[v for v in args.variants.split(",") if v], n=args.n,
                            threads=args.threads, repeats=args.repeats, quick=args.quick,
                            precisions=(None if args.precisions is None
                                        else [p for p in args.precisions.split(",") if p]),
                            compile=not args.no_compile, cloud=args.cloud, weights=args.weights,
                            progress=lambda m: print(m, file=sys.stderr, flush=True))
    print(format_report(r))
    if args.json:
        Path(args.json).write_text(json.dumps(r, indent=1, default=str) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
