#!/usr/bin/env bash
# A history in which one backend becomes slower for real, and a second machine description.
#
#   tools/history_demo.sh DIR [ROUNDS] [SLOW_FROM]
#
# Each round records two runs of the CI guard's scenarios into DIR/history.sqlite, both
# pinned to CPU 0: ipopt-ms alone, then rti-osqp, fatrop-ms and sqp-osqp. From round
# SLOW_FROM on, ipopt-ms's run shares CPU 0 with a busy loop (real CPU contention), so its
# series becomes slower from that run on and the others do not change. Then three rounds of
# the second run under another machine name (--machine), which form series of their own.
# Last, `mpcbench history --changes` and the site in DIR/site.
set -euo pipefail
dir=${1:?usage: tools/history_demo.sh DIR [ROUNDS] [SLOW_FROM]}
rounds=${2:-12}
slow_from=${3:-7}
bin=$(dirname "$0")/../.venv/bin
db=$dir/history.sqlite
mkdir -p "$dir"
run() {  # run NAME ROUND SOLVERS [mpcbench flags...]
    local name=$1 round=$2 solvers=$3
    shift 3
    taskset -c 0 "$bin/mpcbench" run --scenarios fig6,fig7,fig8-9 --solvers "$solvers" --jobs 1 \
        --out "$dir/$name-$round" --history "$db" --overwrite --quiet "$@"
}
for round in $(seq 1 "$rounds"); do
    busy=""
    if [ "$round" -ge "$slow_from" ]; then
        taskset -c 0 "$bin/python" -c "while True: pass" &
        busy=$!
    fi
    run ipopt "$round" ipopt-ms
    if [ -n "$busy" ]; then kill "$busy"; wait "$busy" 2>/dev/null || true; fi
    run qp "$round" rti-osqp,fatrop-ms,sqp-osqp
done
for round in 1 2 3; do
    run other "$round" rti-osqp,fatrop-ms,sqp-osqp --machine "second machine"
done
"$bin/mpcbench" history --db "$db" --changes
"$bin/mpcbench" history --db "$db" --changes --json > "$dir/changes.json"
"$bin/mpcbench" site "$dir/site" --db "$db"
