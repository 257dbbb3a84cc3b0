#!/usr/bin/env bash
# Every number and figure of docs/reproduction.md, from a clean checkout:
#   bash scripts/reproduce.sh            (about 40 minutes on 2 cores)
# Results (JSON, PNG, logs) go to docs/results/. Seeds: evaluation runs use 0..R-1;
# the Kalman process noise is tuned on seeds 1000-1009.
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${OUT:-docs/results}
mkdir -p "$OUT"
run() { local tag=$1; shift; echo "== $tag: toatrack $*"; toatrack "$@" | tee "$OUT/$tag.txt"; }

# Examples 1-5 (Figs. 3, 4, 6-10)
run example1 simulate example1 --runs 100 --seed 0 --json "$OUT/example1.json" --plot "$OUT/example1.png"
run example2 simulate example2 --runs 50 --seed 0 --json "$OUT/example2.json" --plot "$OUT/example2.png"
run example3 simulate example3 --runs 100 --seed 0 --json "$OUT/example3.json" --plot "$OUT/example3.png"
run example4 simulate example4 --runs 50 --seed 0 --json "$OUT/example4.json" --plot "$OUT/example4.png"
run example4-case2 simulate example4-case2 --runs 50 --seed 0 --json "$OUT/example4-case2.json" --plot "$OUT/example4-case2.png"
run example5 simulate example5 --runs 50 --seed 0 --json "$OUT/example5.json" --plot "$OUT/example5.png"
run example5-case2 simulate example5-case2 --runs 50 --seed 0 --json "$OUT/example5-case2.json" --plot "$OUT/example5-case2.png"

# Fig. 5: average RMSE against the multipath level
run fig5 sweep example1 --param noise.multipath_db --values 10,14,18,22,26,30 --runs 40 --seed 0 \
  --json "$OUT/fig5.json" --plot "$OUT/fig5.png"

# Ablations
run abl-delta simulate example1 --estimators kalman,wmma --runs 50 --seed 0 \
  --set navigation.delta=heading-relative --json "$OUT/abl-delta.json"
for b in 0 1 5; do
  run "abl-box$b" simulate example1 --estimators mma,mma-joint,wmma --runs 30 --seed 0 \
    --set estimator.box_halfwidth=$b --json "$OUT/abl-box$b.json"
done
run abl-psd simulate example1 --estimators mma-joint,wmma --runs 50 --seed 0 \
  --set estimator.joint_relaxation=psd --json "$OUT/abl-psd.json"
run abl-iter4 simulate example1 --estimators wmma --runs 50 --seed 0 \
  --set estimator.iterations=4 --json "$OUT/abl-iter4.json"
run abl-rawfix simulate example1 --estimators kalman --runs 100 --seed 0 \
  --set estimator.kalman_process_noise=1000 --json "$OUT/abl-rawfix.json"
run abl-nomultipath simulate example1 --runs 30 --seed 0 --set noise.multipath_db=60 \
  --json "$OUT/abl-nomultipath.json"
