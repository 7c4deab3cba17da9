#!/bin/sh
# Side by side: wirecal's joint calibration against Ceres Solver's, on the same problem, in
# the same run (the ratio is robust to the machine's load; the absolute times are not).
#
#   benches/ceres/run.sh [WIRES POSES [RUNS]]      (default 32 1000 5)
#
# The problem (benches/ceres/problem.rs): WIRES cables on point anchors, POSES poses with
# 1 mm readings and a 0.1 mm / 0.2 mrad pose sensor, anchors + attachments + offsets free
# (7 parameters per wire), plain weighted least squares with the noise as given. wirecal is
# timed as the whole `wirecal calibrate --stages joint` process (reading the files, the
# identifiability check, the iterations, the covariance, the noise and identifiability
# report, writing the profile); Ceres as the whole benches/ceres/joint.cc process (reading
# the numbers, building the problem, solving; no covariance). Both use both cores. Each
# figure is the median of RUNS runs, the two alternating. Needs libceres-dev (Debian:
# `apt-get install libceres-dev`); skips with a message without it. Never run by the tests.
set -eu

here=$(cd "$(dirname "$0")" && pwd)
repo=$(cd "$here/../.." && pwd)
wires=${1:-32}
poses=${2:-1000}
runs=${3:-5}
threads=$(nproc)

if ! [ -f /usr/include/ceres/ceres.h ]; then
    echo "skipped: Ceres Solver is not installed (apt-get install libceres-dev)"
    exit 0
fi

work=${TMPDIR:-/tmp}/wirecal-ceres-$wires-$poses
mkdir -p "$work"
echo "building wirecal and the Ceres program ..."
(cd "$repo" && cargo build --release --quiet --bin wirecal --example calibration_problem)
target=${CARGO_TARGET_DIR:-$repo/target}
wirecal=$target/release/wirecal
g++ -O3 -march=native -std=c++17 -I/usr/include/eigen3 "$here/joint.cc" -o "$work/joint" \
    -lceres -lglog -lgflags
"$target/release/examples/calibration_problem" "$work" "$wires" "$poses" 0

# Wall-clock seconds of one command, its output to FILE.
timed() {
    out=$1
    shift
    start=$(date +%s.%N)
    "$@" >"$out"
    end=$(date +%s.%N)
    awk "BEGIN { print $end - $start }"
}

median() {
    sort -n | awk '{ v[NR] = $1 } END { print v[int((NR + 1) / 2)] }'
}

: >"$work/wirecal.times"
: >"$work/is.times"
: >"$work/ds.times"
: >"$work/timer.times"
load_before=$(cut -d' ' -f1 /proc/loadavg)
i=0
while [ "$i" -lt "$runs" ]; do
    timed "$work/wirecal.txt" "$wirecal" calibrate --profile "$work/nominal.yaml" \
        --samples "$work/samples.csv" --stages joint --free anchors,attachments,offsets \
        --loss none --pose-sigma 0.0001,0.0002 --noise assumed \
        --out "$work/calibrated.yaml" --force >>"$work/wirecal.times"
    timed "$work/is.txt" "$work/joint" "$work/ceres.txt" ITERATIVE_SCHUR "$threads" \
        >>"$work/is.times"
    timed "$work/ds.txt" "$work/joint" "$work/ceres.txt" DENSE_SCHUR "$threads" \
        >>"$work/ds.times"
    # The timer's own cost (the two `date` processes, about 2 ms here), measured on the
    # shell's `true` and taken off every figure: left in, it would count a larger share
    # of the faster program's time.
    timed /dev/null true >>"$work/timer.times"
    i=$((i + 1))
done
load_after=$(cut -d' ' -f1 /proc/loadavg)

timer=$(median <"$work/timer.times")
w=$(median <"$work/wirecal.times" | awk "{ print \$1 - $timer }")
is=$(median <"$work/is.times" | awk "{ print \$1 - $timer }")
ds=$(median <"$work/ds.times" | awk "{ print \$1 - $timer }")

# Both must reach the same anchors (and the truth, within the noise).
python3 - "$work" <<'EOF'
import re, sys
work = sys.argv[1]
def anchors_yaml(path):
    text = open(path).read()
    return [list(map(float, m.split(','))) for m in re.findall(r'^ +anchor: \[([^\]]*)\]', text, re.M)]
ours = anchors_yaml(f"{work}/calibrated.yaml")
truth = anchors_yaml(f"{work}/truth.yaml")
for name in ("is", "ds"):
    lines = [l.split() for l in open(f"{work}/{name}.txt") if l.startswith('w')]
    theirs = [list(map(float, l[1:4])) for l in lines]
    diff = max(abs(a - b) for u, v in zip(ours, theirs) for a, b in zip(u, v))
    print(f"  anchors, wirecal vs Ceres {name.upper()}: largest difference {diff * 1e3:.4f} mm")
err = max(abs(a - b) for u, v in zip(ours, truth) for a, b in zip(u, v))
print(f"  anchors, wirecal vs the truth: largest error {err * 1e3:.3f} mm")
EOF
grep '^summary' "$work/is.txt" "$work/ds.txt" | sed 's/^/  /'
printf '%s\n' "$wires wires x $poses poses, median of $runs runs, load $load_before -> $load_after ($threads cores), the timer's $(awk "BEGIN { printf \"%.1f\", $timer * 1e3 }") ms taken off:"
printf '  wirecal calibrate --stages joint   %6.3f s\n' "$w"
printf '  Ceres ITERATIVE_SCHUR              %6.3f s   (%.2fx wirecal)\n' "$is" "$(awk "BEGIN { print $is / $w }")"
printf '  Ceres DENSE_SCHUR                  %6.3f s   (%.2fx wirecal)\n' "$ds" "$(awk "BEGIN { print $ds / $w }")"
