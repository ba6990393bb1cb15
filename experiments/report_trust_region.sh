#!/usr/bin/env bash
# Reports of the trust-region sweeps (run_pixelworld_trust_region.sh, run_fig5.sh) from their
# committed run folders: <method>_<condition> views of the pixelworld sweep (symlinks) for
# rwdr.report, the stability tables, and Fig. 5 per tetherball preset.
#   bash experiments/report_trust_region.sh
set -eu
PY=${PY:-.venv/bin/python}
R=docs/results
PIXELWORLD=$R/pixelworld_trust_region/runs
TETHERBALL=$R/fig5/runs
VIEWS=outputs/trust_region_views  # scratch: the symlinked views rwdr.report reads
view() {  # name "condition:method ..."
  local dir=$VIEWS/$1; rm -rf "$dir"; mkdir -p "$dir"
  for pair in $2; do
    local condition=${pair%%:*} method=${pair##*:}
    ln -s "$(realpath $PIXELWORLD/$condition/$method)" "$dir/${method}_$condition"
  done
}
view trust_region "plain:none plain:pca plain:rwpca trust_region:none trust_region:pca trust_region:rwpca"
view dims_rules "trust_region:pca trust_region:rwpca trust_region_controller:pca trust_region_controller:rwpca trust_region_monotone:pca trust_region_monotone:rwpca"
for name in trust_region dims_rules; do
  $PY -m rwdr.report $VIEWS/$name --out $R/pixelworld_$name --expected-seeds 5 \
    --title "pixelworld: $name"
done
$PY experiments/stability_table.py $PIXELWORLD > $R/pixelworld_trust_region/stability.md
$PY -m rwdr.report $TETHERBALL/tetherball --out $R/fig5 --expected-seeds 10 --title "Fig. 5 (tetherball)"
$PY -m rwdr.report $TETHERBALL/tetherball_hard --out $R/fig5_hard --expected-seeds 10 \
  --title "Fig. 5 (tetherball_hard)"
$PY experiments/stability_table.py $TETHERBALL --rate eval_return_rate --late 50 > $R/fig5/stability.md
