#!/usr/bin/env bash
# Issue 12's figures and tables from the sweeps of run_issue12_pixelworld.sh and
# run_issue12_tetherball.sh: <method>_<condition> views of the pixelworld sweep (symlinks) for
# rwdr.report, the stability table, and Fig. 5 per tetherball preset.
#   bash docs/results/commands/issue12_report.sh [SWEEP_ROOT]
set -eu
ROOT=${1:-outputs/issue12}
PY=${PY:-.venv/bin/python}
OUT=docs/results/issue12
mkdir -p $OUT docs/figures
view() {  # name "condition:method ..."
  local dir=$ROOT/views/$1; rm -rf "$dir"; mkdir -p "$dir"
  for pair in $2; do
    local condition=${pair%%:*} method=${pair##*:}
    ln -s "$(realpath $ROOT/pixelworld/$condition/$method)" "$dir/${method}_$condition"
  done
}
view trust_region "plain:none plain:pca plain:rwpca trust_region:none trust_region:pca trust_region:rwpca"
view dims_rules "trust_region:pca trust_region:rwpca trust_region_controller:pca trust_region_controller:rwpca trust_region_monotone:pca trust_region_monotone:rwpca"
for name in trust_region dims_rules; do
  $PY -m rwdr.report $ROOT/views/$name --out $OUT/pixelworld_$name --expected-seeds 5 \
    --title "pixelworld: $name (issue 12)"
  cp $OUT/pixelworld_$name/fig_return.png docs/figures/issue12_pixelworld_$name.png
done
$PY docs/results/commands/issue12_tables.py $ROOT/pixelworld > $OUT/pixelworld_stability.md
for preset in tetherball tetherball_hard; do
  [ -d $ROOT/tetherball/$preset ] || continue
  $PY -m rwdr.report $ROOT/tetherball/$preset --out $OUT/$preset --expected-seeds 10 \
    --title "Fig. 5 ($preset, issue 12)"
  cp $OUT/$preset/fig_return.png docs/figures/fig5_$preset.png
  $PY docs/results/commands/issue12_tables.py $ROOT/tetherball --rate eval_return_rate \
    --late 50 > $OUT/tetherball_stability.md
done
