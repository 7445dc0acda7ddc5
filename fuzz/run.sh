#!/usr/bin/env bash
# Runs every fuzz target (or those named after SECONDS) for SECONDS
# (default 60) each, one after another, and prints what each found:
#   fuzz/run.sh 60            all of them, a minute each
#   fuzz/run.sh 600 config    one, ten minutes Needs a nightly toolchain and cargo-fuzz:
#   rustup toolchain install nightly && cargo install cargo-fuzz
# Seeds come from fuzz/seeds/TARGET (valid inputs); the corpus grows in
# fuzz/corpus/TARGET and crashes land in fuzz/artifacts/TARGET (both ignored by git).
set -euo pipefail
cd "$(dirname "$0")"
seconds="${1:-60}"
shift || true
targets="${*:-$(cargo +nightly fuzz list)}"
status=0
for t in $targets; do
    mkdir -p "corpus/$t"
    seeds=()
    [ -d "seeds/$t" ] && seeds=("seeds/$t")
    echo "== $t: ${seconds} s"
    if cargo +nightly fuzz run "$t" "corpus/$t" "${seeds[@]}" -- \
        -max_total_time="$seconds" -max_len=65536 -print_final_stats=1 2>"/tmp/kinectd-fuzz-$t.log"; then
        grep -E "^stat::number_of_executed_units|^stat::new_units_added" "/tmp/kinectd-fuzz-$t.log" | tr '\n' ' '
        echo " -> no crash"
    else
        status=1
        echo "-> FOUND a failure: $(ls "artifacts/$t" 2>/dev/null | head -1); log /tmp/kinectd-fuzz-$t.log"
    fi
done
exit $status
