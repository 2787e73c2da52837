#!/usr/bin/env bash
# The CUDA path measured in one go, in about 16 minutes, on a machine with a GPU and no network.
#
#   scripts/gpu_check.sh prepare      here (with the package index): the wheels such a machine
#                                     lacks (ale-py, gymnasium) into .gpu-wheels/, 3.5 MB
#   scripts/gpu_check.sh [OUT_DIR]    there, in the repository root, with a CUDA build of PyTorch
#                                     already installed: installs the wheels, runs the GPU tests,
#                                     `bench --device cuda` for every agent, a `--seeds 2,8` Nature
#                                     bench of seed batches, and a timed 10M-frame
#                                     `nature` run with 64 envs; writes OUT_DIR/gpu_check.json
#                                     (default: $OUT, else the current directory) and the logs
#
# Each step has its own time limit, so a slow one cannot take the rest with it; the JSON file
# says what each step did (exit status, seconds, figures).
set -u
cd "$(dirname "$0")/.."
PYTHON=${PYTHON:-python3}
WHEELS=.gpu-wheels

if [ "${1:-}" = "prepare" ]; then
    ${PIP:-.venv/bin/pip} download --quiet --disable-pip-version-check --dest "$WHEELS" --only-binary=:all: \
        --python-version "${GPU_PYTHON_VERSION:-3.12}" --platform manylinux_2_28_x86_64 --platform manylinux2014_x86_64 \
        --no-deps "ale-py>=0.11,<0.13" "gymnasium>=1.0,<2" farama-notifications
    grep -qx "/$WHEELS/" .git/info/exclude 2>/dev/null || echo "/$WHEELS/" >> .git/info/exclude
    ls -l "$WHEELS"
    exit 0
fi

OUT_DIR=${1:-${OUT:-.}}
mkdir -p "$OUT_DIR"
export PYTHONPATH="$PWD/src${PYTHONPATH:+:$PYTHONPATH}"
RESULTS="$OUT_DIR/gpu_check.jsonl"
: > "$RESULTS"
ADQN=("$PYTHON" -c 'import sys; from atari_dqn.cli import main; sys.exit(main(sys.argv[1:]))')  # atari-dqn
record() {  # record NAME RC SECONDS [JSON]: one line of the results
    echo "{\"step\": \"$1\", \"rc\": $2, \"seconds\": $3${4:+, \"result\": $4}}" >> "$RESULTS"
}

# 1. What the machine has, and the two packages its image lacks (no network there: the wheels travel).
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader > "$OUT_DIR/gpu.txt" 2>&1
"$PYTHON" -c 'import ale_py, gymnasium' 2>/dev/null ||
    "$PYTHON" -m pip install --quiet --no-index --find-links "$WHEELS" --no-deps ale-py gymnasium farama-notifications \
        > "$OUT_DIR/install.log" 2>&1
"$PYTHON" - > "$OUT_DIR/versions.json" <<'PY'
import json, torch, ale_py, numpy
print(json.dumps({"torch": torch.__version__, "cuda": torch.version.cuda, "gpu": torch.cuda.get_device_name(0),
                  "ale_py": ale_py.__version__, "numpy": numpy.__version__}))
PY
record versions $? 0 "$(cat "$OUT_DIR/versions.json" 2>/dev/null || echo null)"

# 2. The tests that need a GPU (the captured update against the CPU), and the agent's own.
start=$SECONDS
timeout 150 "$PYTHON" -m pytest -q -p no:cacheprovider tests/test_staging.py tests/test_agent.py tests/test_optimizers.py \
    > "$OUT_DIR/tests.log" 2>&1
record tests $? $((SECONDS - start)) "\"$(tail -1 "$OUT_DIR/tests.log" | tr -d '"\\')\""

# 3. bench --device cuda, every agent (short windows: 2 s per part).
for agent in nature double dueling prioritized noisy mdqn c51 qrdqn iqn rainbow dopamine-rainbow der; do
    start=$SECONDS
    timeout 45 "${ADQN[@]}" bench --agent "$agent" --device cuda --seconds 2 --json > "$OUT_DIR/bench-$agent.json" \
        2> "$OUT_DIR/bench-$agent.log"
    rc=$?
    record "bench $agent" $rc $((SECONDS - start)) "$( [ $rc = 0 ] && cat "$OUT_DIR/bench-$agent.json" || echo null)"
done

# 3b. Seeds as a batch on the GPU: the Nature CNN, one run against batches of 2 and 8 (2 s a measurement).
start=$SECONDS
timeout 240 "${ADQN[@]}" bench --agent nature --device cuda --seeds 2,8 --seconds 2 --json > "$OUT_DIR/bench-seeds-nature.json" \
    2> "$OUT_DIR/bench-seeds-nature.log"
rc=$?
record "bench nature --seeds 2,8" $rc $((SECONDS - start)) "$( [ $rc = 0 ] && cat "$OUT_DIR/bench-seeds-nature.json" || echo null)"

# 4. 10M frames of nature with 64 envs (replay ratio kept: 16 updates per vector step), timed.
RUN=/tmp/gpu-check-nature-10M
rm -rf "$RUN"
start=$SECONDS
timeout 420 "${ADQN[@]}" train --agent nature --game DemonAttack --frames 10M --envs 64 --device cuda --no-progress \
    --run-dir "$RUN" --set eval_period_frames=0 --set checkpoint_replay=false --set checkpoint_period_frames=10M \
    > "$OUT_DIR/train.log" 2>&1
rc=$?
seconds=$((SECONDS - start))
last=$("$PYTHON" -c "
import csv, json, sys
rows = list(csv.DictReader(open('$RUN/train.csv')))
print(json.dumps({k: rows[-1][k] for k in ('frames', 'updates', 'frames_per_s')}) if rows else 'null')
" 2>/dev/null || echo null)
record "train nature 10M frames, 64 envs" $rc $seconds "$last"
cp "$RUN/train.csv" "$OUT_DIR/train.csv" 2>/dev/null

# Everything in one JSON file.
"$PYTHON" -c "
import json
steps = [json.loads(line) for line in open('$RESULTS')]
json.dump(steps, open('$OUT_DIR/gpu_check.json', 'w'), indent=1)
print(json.dumps([{k: s[k] for k in ('step', 'rc', 'seconds')} for s in steps]))
"
