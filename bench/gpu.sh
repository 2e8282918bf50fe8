#!/usr/bin/env bash
# The lent NVIDIA GPU machine in one device call: the whole test suite on NVIDIA's OpenCL and
# NVIDIA's GL (through EGL), then the benchmarks, each step with a time budget, the whole inside
# GPU_SH_SECONDS (default 565 s, under the call's 10 minutes). GPU_SH_DEVICE (default nvidia) and
# PYTHON (default python3) let the script's logic be checked elsewhere, GPU_SH_TESTS=0 without the
# test suite, e.g. on PoCL with small budgets:
#   GPU_SH_DEVICE=pocl GPU_SH_TESTS=0 GPU_SH_SECONDS=150 PYTHON=.venv/bin/python OUT=/tmp/g bash bench/gpu.sh
#
#   run(command="bash bench/gpu.sh", carry=[".whl"], timeout_s=600)       # from the repository root
#
# .whl/ is the recipe's (shared/device/README.md: fetch-wheels.sh, then setup-opencl.sh, which
# this sources). Steps, in order of importance (a step gets what is left when its budget is not):
#   tests      pytest on CLVOX_DEVICE=nvidia in four processes at once (disjoint test files),
#              -m "not mitsuba and not browser": neither Mitsuba 3 nor Chromium is on that machine;
#              CI runs those tests on the CPU. Skips are listed with their reasons (-rs).
#   sort       bench/sort.py at 16M and 35.2M keys: clvox's radix and bitonic sorts, torch.sort
#              (CUB) and CuPy, pyopencl's radix sort, numpy's argsort (Figure 11's baseline; not at
#              35.2M when 16M took over 3 s a run)
#   gl_probe   bench/gl_probe.py: NVIDIA GL's rules against the "nvidia" rule set, bindless layout,
#              OpenCL-vs-GL agreement at 1, 2, 4, 8, 16 samples
#   slices, preview (two sizes), then voxelize: the paper's four configurations, one process each
#              (merged into one results file), then viewer, prep and accuracy where bench/ has them.
# Results in $OUT (default bench/results/gpu): summary.txt (a line per step and the figures that
# matter), tests.log, results.tgz (every results file named <benchmark>-<device tag>.json as
# bench/paper.py reads them, plots, frames, logs: `tar xzf results.tgz -C bench/results`, then
# `python bench/paper.py` fills the GPU column of bench/results/paper.md), and copies of the
# sort and gl_probe results.
set -u
cd "$(dirname "$0")/.."
OUT=${OUT:-bench/results/gpu}
DEADLINE=$((SECONDS + ${GPU_SH_SECONDS:-565}))
WORK=$(mktemp -d)
R=$WORK/results
LOGS=$R/logs
SUMMARY=$OUT/summary.txt
mkdir -p "$OUT" "$R" "$LOGS"
: > "$SUMMARY"
note() { echo "$*" >> "$SUMMARY"; }

DEV=${GPU_SH_DEVICE:-nvidia}
PY=${PYTHON:-python3}
if [ -f .whl/setup-opencl.sh ]; then
    source .whl/setup-opencl.sh || { note "setup: .whl/setup-opencl.sh failed"; exit 1; }
else
    note "setup: no .whl/setup-opencl.sh here, the Python environment as it is"
fi
export PYTHONPATH=$PWD${PYTHONPATH:+:$PYTHONPATH} CLVOX_DEVICE=$DEV
TAG=$("$PY" -c "import sys; sys.path.insert(0, 'bench')
from _common import device_tag
from clvox.cl import get_runtime
print(device_tag(get_runtime('$DEV')))") || { note "setup: no OpenCL device $DEV"; cat "$SUMMARY"; exit 1; }
note "device tag $TAG; $(nvidia-smi --query-gpu=name,driver_version --format=csv,noheader 2>/dev/null)"

# budget SECONDS: the step's seconds, or what is left before the deadline (less 5 s of margin)
budget() { local left=$((DEADLINE - SECONDS - 5)); echo $(($1 < left ? $1 : left)); }

step() {  # step NAME BUDGET COMMAND...: run COMMAND with its output in logs/NAME.log
    local name=$1 b; b=$(budget "$2"); shift 2
    if ((b < 10)); then note "$name: not run, ${b} s left"; return; fi
    local t0=$SECONDS
    timeout --kill-after=5 "$b" "$@" > "$LOGS/$name.log" 2>&1
    local rc=$?
    note "$name: exit $rc in $((SECONDS - t0)) s (budget $b s)$( ((rc == 124)) && echo ', TIMED OUT')"
}

bench() {  # bench NAME BUDGET ARGS...: bench/NAME.py on the GPU, results into $R/NAME-$TAG.json
    local name=$1 b=$2; shift 2
    if [ ! -f "bench/$name.py" ]; then note "$name: bench/$name.py is not in this tree, not run"; return; fi
    step "$name" "$b" "$PY" "bench/$name.py" --device "$DEV" --out "$R/$name-$TAG.json" "$@"
}

# --- the test suite: four processes on disjoint test files -------------------------------------
tests() {
    local b; b=$(budget "$1")
    # about equal shares of the suite's time on two CPU cores here (PoCL, llvmpipe)
    local groups=("tests/viewer tests/commands" "tests/compositor tests/planning tests/io"
                  "tests/export tests/voxelizer")
    local ignore=() g d pids=() t0=$SECONDS rc=0
    for g in "${groups[@]}"; do for d in $g; do ignore+=(--ignore="$d"); done; done
    groups+=("tests ${ignore[*]}")  # everything else
    note "tests: mitsuba and browser tests deselected (no Mitsuba 3 or Chromium on this machine; CI runs them on the CPU)"
    local i=0
    for g in "${groups[@]}"; do
        # shellcheck disable=SC2086
        timeout --kill-after=5 "$b" "$PY" -m pytest -q -p no:cacheprovider -rfEs -m "not mitsuba and not browser" \
            $g > "$LOGS/tests-$i.log" 2>&1 &
        pids+=($!)
        i=$((i + 1))
    done
    for i in "${!pids[@]}"; do
        wait "${pids[$i]}"
        local r=$?
        ((r == 5)) && r=0  # pytest: no test selected in the group
        ((r != 0)) && rc=$r
        note "tests group $i (${groups[$i]%% --ignore*}): exit $r: $(grep -E '^[0-9]+ (passed|failed)|(passed|failed|error).* in [0-9.]+s' "$LOGS/tests-$i.log" | tail -1)"
    done
    cat "$LOGS"/tests-*.log > "$OUT/tests.log"
    note "tests: exit $rc in $((SECONDS - t0)) s (budget $b s); failures and skips with reasons in tests.log"
}

if [ "${GPU_SH_TESTS:-1}" = 1 ]; then tests 230; else note "tests: not run (GPU_SH_TESTS=${GPU_SH_TESTS})"; fi
bench sort 90 --sizes 16777216 35225388 --repeat 5 --budget 2 --max-seconds 3 \
    --methods clvox-radix clvox-bitonic pyopencl-radix torch-sort cupy-argsort numpy-argsort
bench gl_probe 75
bench slices 35 --repeat 1
bench preview 45 --sizes 1280x720 1920x1080 --repeat 2
for cfg in far-low far-high close-low close-high; do
    step "voxelize-$cfg" 40 "$PY" bench/voxelize.py --device "$DEV" --configs "$cfg" --out "$R/voxelize-$TAG-$cfg.json"
done
"$PY" - "$R" "$TAG" <<'EOF' && note "voxelize: merged into voxelize-$TAG.json"
import json, sys
from pathlib import Path
r, tag = Path(sys.argv[1]), sys.argv[2]
parts = [json.loads(p.read_text()) for cfg in ("far-low", "far-high", "close-low", "close-high")
         if (p := r / f"voxelize-{tag}-{cfg}.json").exists()]
if not parts:
    sys.exit(1)
merged = {**parts[0], "rows": [row for part in parts for row in part["rows"]]}
(r / f"voxelize-{tag}.json").write_text(json.dumps(merged, indent=2) + "\n")
for cfg in ("far-low", "far-high", "close-low", "close-high"):
    (r / f"voxelize-{tag}-{cfg}.json").unlink(missing_ok=True)
EOF
bench viewer 30 --seconds 4
bench prep 25
bench accuracy 100 --no-mitsuba  # the tubes table: 30 s here (PoCL), mostly numpy judging on the host

# --- what comes back ---------------------------------------------------------------------------
"$PY" - "$R" "$TAG" >> "$SUMMARY" <<'EOF'
import json, sys
from pathlib import Path
r, tag = Path(sys.argv[1]), sys.argv[2]
p = r / f"sort-{tag}.json"
if p.exists():
    rows = {(x["method"], x["n"]): x for x in json.loads(p.read_text())["rows"] if "mkeys_per_s" in x}
    for n in sorted({n for _, n in rows}):
        ours, cub = rows.get(("clvox-radix", n)), rows.get(("torch-sort", n))
        if ours and cub:
            print(f"sort N={n}: clvox-radix {ours['mkeys_per_s']:.0f} Mkeys/s, torch.sort (CUB) "
                  f"{cub['mkeys_per_s']:.0f}: {100 * ours['mkeys_per_s'] / cub['mkeys_per_s']:.1f} % "
                  f"({'correct' if ours['correct'] else 'WRONG'})")
p = r / f"gl_probe-{tag}.json"
if p.exists():
    g = json.loads(p.read_text())
    print(f"gl_probe: rule set {g.get('rule_set')}, measured {g.get('measured_rule_set')}")
    for s, c in g.get("checks_against_cl", {}).items():
        print(f"gl_probe {s}x: " + ", ".join(f"{k} {v}" for k, v in c.items() if "match" in k))
    for s, v in (g.get("worst_agreement") or {}).items():
        print(f"gl_probe {s}x: worst agreement {100 * v:.3f} %")
    print(f"gl_probe bindless: {g.get('bindless')}")
EOF
cp "$R/sort-$TAG.json" "$R/gl_probe-$TAG.json" "$OUT/" 2>/dev/null
tar czf "$OUT/results.tgz" -C "$R" .
rm -rf "$WORK"
note "done in $SECONDS s; results.tgz holds $(tar tzf "$OUT/results.tgz" | grep -c '\.json$') results files"
cat "$SUMMARY"
