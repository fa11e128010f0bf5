#!/usr/bin/env bash
# Background CPU training campaign: start a run, or resume it from its latest checkpoint.
#
#   nohup scripts/campaign.sh RUN_DIR >/dev/null 2>&1 &
#   tail -f RUN_DIR/campaign.log            # one line per log interval, epoch and checkpoint
#   kill -TERM "$(cat RUN_DIR/campaign.pid)" # stops after the current step, with a checkpoint
#
# Run the same command again (this session or a later one) to continue: a RUN_DIR that holds
# checkpoint.pt is resumed exactly (pcnormal.train's --resume), else a new run starts with the
# settings below. Only one campaign per RUN_DIR runs at a time (a lock file). When the run has
# finished all its epochs the script writes RUN_DIR/DONE and exits. A crash is retried after a
# pause, at most MAX_FAILURES times in a row. Keep RUN_DIR outside the work tree if the tree may
# be laid anew between sessions (e.g. /work/data/runs/ours-l).
#
# Settings (environment variables; they only matter when a run STARTS, except those marked *,
# which also apply on resume, and those marked +, which change a resumed run's recipe when set
# explicitly — the log's "resume" record lists what changed):
#   MODEL=ours-l                 ours | ours-l
#   INIT=                        weights file to start from (pcnormal train --init), e.g. a
#                                shipped file, when the run folder of the last run is gone
#   MESHES=<repo>/../shared/data/meshes/train      mesh folder(s), ':'-separated, sampled in memory
#                                exactly as `pcnormal make-dataset` would ("" for none)
#   DENSITY=0                    1: also the two varying-density copies of every mesh
#   STRETCHED_COPIES=0 MAX_STRETCH=1.5   K randomly stretched copies of every mesh (more shapes)
#   MESH_SEED=0                  make-dataset's --seed for MESHES: another seed draws new
#                                samples, noise and stretches of the same meshes
#   MESH_REDRAW=0                K: draw the MESHES clouds anew every K epochs (0: once per run;
#                                each new draw costs a data build, ~4-5 min for the campaign's set)
#   DATA=<repo>/../shared/data/pcpnet-train        PCPNet-layout folder(s), ':'-separated ...
#   LISTS=trainingset_partial.txt                  ... and their list files, ':'-separated
#   + EPOCHS=40 PATCHES_PER_SHAPE=100 BATCH_SIZE=32 LR=5e-4 + MILESTONES=24,32,36
#   + PATCH_SCHEDULE=0:128,8:256,16:448,24:700     epoch:N (N = 700 from epoch 24 on)
#   SEED=2022
#   AUGMENT=none                 flips: random x/y flips of each patch's PCA frame (--augment)
#   LOSS_SIN2=0                  weight of the squared-sine loss term (--loss-sin2; 0: the paper's)
#   VAL_DIR= VAL_LIST= VAL_QUERIES=200             per-epoch validation RMSE (optional)
#   * PROCESSES=1                data-parallel training processes (pcnormal train --processes),
#                                one thread each (NUM_THREADS must then be 1)
#   * NUM_THREADS=1              torch threads; 1 is the safe choice on a shared 2-core machine
#                                (oversubscribed OpenMP threads spin and slow down 10x)
#   * PRECISION=auto             bf16 autocast on AMX CPUs, else fp32
#   * TRAIN_STEP=auto            auto | reference | fast | compiled (auto: compiled on the CPU)
#   * NICE=0                     scheduling niceness of the trainer. Measured on this 2-core machine:
#                                at nice 10 the trainer fell from 78 to 4-6 patches/s as soon as two
#                                other jobs ran, so the default no longer yields.
#   * CHECKPOINT_MINUTES=10      wall-clock checkpoint interval
#   * MAX_MINUTES=               stop (with a checkpoint) after this many minutes
#   * PYTHON=python              interpreter with pcnormal importable
#
# The recipe differs from the paper's (900 epochs x 32k patches at batch 100, N = 700) because
# this is a CPU: far fewer patches, a batch that fits in memory at N = 700, milestones scaled to
# the epochs, and a progressive patch size. Every choice lands in RUN_DIR/config.json, the
# checkpoint and the weights' metadata.
set -u
# The whole script is one { ... } block, so bash has parsed all of it before running any of it:
# editing this file while a campaign runs cannot change what the running campaign does.
{
usage() { sed -n '2,8p' "$0" >&2; exit 2; }
[ $# -eq 1 ] || usage
RUN_DIR=$1
REPO=$(cd "$(dirname "$0")/.." && pwd)
SHARED=$(cd "$REPO/.." && pwd)/shared
PYTHON=${PYTHON:-python}
mkdir -p "$RUN_DIR" || exit 1
RUN_DIR=$(cd "$RUN_DIR" && pwd)
LOG="$RUN_DIR/campaign.log"

exec 9>"$RUN_DIR/.campaign.lock"
if ! flock -n 9; then
    echo "campaign: another campaign is running on $RUN_DIR" >&2
    exit 1
fi
echo $$ >"$RUN_DIR/campaign.pid"
trap 'rm -f "$RUN_DIR/campaign.pid"' EXIT
say() { echo "$(date -u +%FT%TZ) $*" >>"$LOG"; }

child=
stopping=0
on_signal() {
    stopping=1
    say "signal: asking the trainer to checkpoint and stop"
    [ -n "$child" ] && kill -TERM "$child" 2>/dev/null
}
trap on_signal TERM INT HUP

export PCN_RUN_DIR="$RUN_DIR" \
    PCN_MODEL="${MODEL:-ours-l}" \
    PCN_INIT="${INIT:-}" \
    PCN_MESHES="${MESHES-$SHARED/data/meshes/train}" \
    PCN_DENSITY="${DENSITY:-0}" \
    PCN_STRETCH_K="${STRETCHED_COPIES:-0}" PCN_STRETCH_MAX="${MAX_STRETCH:-1.5}" \
    PCN_MESH_SEED="${MESH_SEED:-0}" PCN_MESH_REDRAW="${MESH_REDRAW:-0}" \
    PCN_DATA="${DATA-$SHARED/data/pcpnet-train}" \
    PCN_LISTS="${LISTS-trainingset_partial.txt}" \
    PCN_EPOCHS="${EPOCHS:-40}" \
    PCN_PPS="${PATCHES_PER_SHAPE:-100}" \
    PCN_BATCH="${BATCH_SIZE:-32}" \
    PCN_LR="${LR:-5e-4}" \
    PCN_MILESTONES="${MILESTONES:-24,32,36}" \
    PCN_SCHEDULE="${PATCH_SCHEDULE-0:128,8:256,16:448,24:700}" \
    PCN_RECIPE_SET="${EPOCHS+epochs,}${MILESTONES+milestones,}${PATCH_SCHEDULE+patch_schedule,}" \
    PCN_SEED="${SEED:-2022}" \
    PCN_AUGMENT="${AUGMENT:-none}" \
    PCN_LOSS_SIN2="${LOSS_SIN2:-0}" \
    PCN_VAL_DIR="${VAL_DIR:-}" PCN_VAL_LIST="${VAL_LIST:-}" PCN_VAL_Q="${VAL_QUERIES:-200}" \
    PCN_THREADS="${NUM_THREADS:-1}" \
    PCN_PROCESSES="${PROCESSES:-1}" \
    PCN_PRECISION="${PRECISION:-auto}" \
    PCN_STEP="${TRAIN_STEP:-auto}" \
    PCN_CKPT_MIN="${CHECKPOINT_MINUTES:-10}" \
    PCN_MAX_MIN="${MAX_MINUTES:-}"
export PYTHONPATH="$REPO${PYTHONPATH:+:$PYTHONPATH}"
export OMP_WAIT_POLICY=${OMP_WAIT_POLICY:-PASSIVE}

failures=0
while :; do
    say "starting trainer ($( [ -f "$RUN_DIR/checkpoint.pt" ] && echo resume || echo new run ))"
    nice -n "${NICE:-0}" "$PYTHON" - <<'PY' >>"$LOG" 2>&1 &
import json, os, sys, time
from pcnormal.errors import PcnormalError
from pcnormal.train import CHECKPOINT, train_from_args

env = os.environ
run = env["PCN_RUN_DIR"]
split = lambda v: [x for x in v.split(":") if x]
args = {"num_threads": int(env["PCN_THREADS"]), "processes": int(env["PCN_PROCESSES"]),
        "precision": env["PCN_PRECISION"],
        "train_step": env["PCN_STEP"],
        "checkpoint_minutes": float(env["PCN_CKPT_MIN"]),
        "max_minutes": float(env["PCN_MAX_MIN"]) if env["PCN_MAX_MIN"] else None}
if os.path.exists(os.path.join(run, CHECKPOINT)):
    args["resume"] = run
    given = {"epochs": int(env["PCN_EPOCHS"]), "milestones": env["PCN_MILESTONES"],
             "patch_schedule": env["PCN_SCHEDULE"] or None}
    args.update({k: given[k] for k in split(env["PCN_RECIPE_SET"].replace(",", ":"))})
else:
    args.update(out=run, model=env["PCN_MODEL"], meshes=split(env["PCN_MESHES"]),
                mesh_density_variants=env["PCN_DENSITY"] == "1",
                mesh_stretched_copies=int(env["PCN_STRETCH_K"]),
                mesh_max_stretch=float(env["PCN_STRETCH_MAX"]),
                mesh_seed=int(env["PCN_MESH_SEED"]), mesh_redraw=int(env["PCN_MESH_REDRAW"]),
                data=split(env["PCN_DATA"]),
                lists=split(env["PCN_LISTS"]), epochs=int(env["PCN_EPOCHS"]),
                patches_per_shape=int(env["PCN_PPS"]), batch_size=int(env["PCN_BATCH"]),
                lr=float(env["PCN_LR"]), milestones=env["PCN_MILESTONES"],
                patch_schedule=env["PCN_SCHEDULE"] or None, seed=int(env["PCN_SEED"]),
                augment=env["PCN_AUGMENT"], loss_sin2=float(env["PCN_LOSS_SIN2"]) or None,
                log_every=1, init_weights=env["PCN_INIT"] or None)
    if env["PCN_VAL_DIR"]:
        args.update(val_data=env["PCN_VAL_DIR"], val_list=env["PCN_VAL_LIST"],
                    val_queries=int(env["PCN_VAL_Q"]))

def show(rec):
    kind = rec.get("kind")
    stamp = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
    if kind == "train":
        print(f"{stamp} step {rec['step']} epoch {rec['epoch']} N={rec['patch_size']} "
              f"loss {rec['loss']:.4f} (sin {rec.get('loss_sin', 0):.4f}, "
              f"sin2 {rec.get('loss_sin2', 0):.4f}, w {rec.get('loss_weight', 0):.4f}) "
              f"lr {rec['lr']:.2e} {rec['patches_per_s']:.2f} patches/s", flush=True)
    elif kind in ("epoch", "checkpoint", "start", "resume", "redraw", "stop", "nonfinite"):
        rec = {k: v for k, v in rec.items() if k not in ("shapes", "val_per_shape")}
        print(f"{stamp} {kind}: {json.dumps(rec)}", flush=True)

try:
    result = train_from_args(args, progress=show)
except PcnormalError as err:
    print(f"campaign: error: {err}", flush=True)
    sys.exit(3)
print(f"campaign: trainer stopped: {result.stop_reason}", flush=True)
sys.exit(0 if result.stop_reason == "done" else 10)
PY
    child=$!
    wait "$child"; rc=$?
    # wait returns early when a trapped signal arrives: wait for the trainer's checkpoint.
    while kill -0 "$child" 2>/dev/null; do wait "$child"; rc=$?; done
    child=
    if [ "$rc" -eq 0 ]; then
        say "run finished all epochs"
        touch "$RUN_DIR/DONE"
        break
    fi
    if [ "$stopping" -eq 1 ] || [ "$rc" -eq 10 ]; then
        say "trainer stopped cleanly (exit $rc); run this script again to continue"
        break
    fi
    if [ "$rc" -eq 3 ]; then
        say "configuration or data error (see above); not retrying"
        break
    fi
    failures=$((failures + 1))
    if [ "$failures" -ge "${MAX_FAILURES:-5}" ]; then
        say "trainer failed $failures times in a row (last exit $rc); giving up"
        break
    fi
    say "trainer exited with $rc; retrying from the last checkpoint in 60 s"
    sleep 60 &
    wait $! 2>/dev/null
    [ "$stopping" -eq 1 ] && break
done
exit 0
}
