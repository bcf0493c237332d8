#!/usr/bin/env bash
# Build the cargo-fuzz targets on the stable toolchain, write the seed corpus from real files
# (seeds.py) and run each target for SECONDS (default 600), one after another. Prints each
# target's executions; a crash stops that target and is saved under fuzz/artifacts/TARGET/.
#   bash fuzz/run.sh [SECONDS] [TARGET...]
set -euo pipefail
cd "$(dirname "$0")"
secs=${1:-600}
shift || true
targets=("${@:-legacy idx features state config plan}")
targets=(${targets[@]})
command -v cargo-fuzz >/dev/null || cargo install cargo-fuzz --locked
export RUSTC_BOOTSTRAP=1
cargo fuzz build -O
py=${PYTHON:-python3}
[ -d corpus/plan ] || "$py" seeds.py "${SHARED:-../../shared}" "${CURIO_CACHE_DIR:-$HOME/.cache/curio}"
bin=target/x86_64-unknown-linux-gnu/release
mkdir -p logs
for t in "${targets[@]}"; do
  mkdir -p "artifacts/$t" "work/$t"
  echo "== $t: ${secs}s"
  set +e
  "$bin/$t" "work/$t" "corpus/$t" -max_total_time="$secs" -timeout=10 -rss_limit_mb=2048 \
    -max_len=65536 -print_final_stats=1 -artifact_prefix="artifacts/$t/" >"logs/$t.log" 2>&1
  rc=$?
  set -e
  grep -a -E "stat::number_of_executed_units|stat::peak_rss_mb|^Done|SUMMARY|panicked" "logs/$t.log" || true
  echo "exit $rc"
done
