#!/usr/bin/env bash
# docs/figures/tensorboard.png: TensorBoard in headless Chromium (Debian's `chromium`), on a
# make-train run (scalars, images) and a 4-run LQR sweep (HParams), stacked with Pillow.
#   bash experiments/tensorboard_screenshot.sh
set -eu
PY=${PY:-.venv/bin/python}
TMP=$(mktemp -d)
$PY -m rwdr.train task=pixelworld reducer=rwpca algo=reps iterations=20 eval.every=5 \
  log.progress=false hydra.run.dir=$TMP/run
$PY -m rwdr.train -m task=lqr reducer=pca,rwpca seed=0,1 iterations=5 eval.every=1 \
  log.progress=false hydra.sweep.dir=$TMP/sweep
mkdir -p $TMP/view && ln -s $TMP/run/tensorboard $TMP/view/pixelworld_rwpca_reps_s0
shot() {  # logdir port url-fragment height output
  .venv/bin/tensorboard --logdir $1 --port $2 >/dev/null 2>&1 & local tb=$!
  sleep 8
  chromium --headless=new --no-sandbox --use-angle=swiftshader --enable-unsafe-swiftshader \
    --hide-scrollbars --window-size=1300,$4 --virtual-time-budget=20000 --screenshot=$5 \
    "http://localhost:$2/?darkMode=false#$3" >/dev/null 2>&1
  kill $tb
}
shot $TMP/view 6101 "scalars&tagFilter=eval%2F(return%7Cdelivery_rate)%7Creducer%2Fdims%7Ctrain%2Freturn%7Ccontroller%2Fkl%24" 1000 $TMP/scalars.png
shot $TMP/view 6102 images 1000 $TMP/images.png
shot $TMP/sweep 6103 hparams 500 $TMP/hparams.png
$PY - "$TMP" <<'PYEOF'
import sys
from PIL import Image
tmp = sys.argv[1]
parts = [
    Image.open(f"{tmp}/scalars.png").crop((0, 0, 1300, 1000)),
    Image.open(f"{tmp}/images.png").crop((0, 60, 1300, 820)),
    Image.open(f"{tmp}/hparams.png").crop((0, 60, 1300, 500)),
]
out = Image.new("RGB", (1300, sum(p.height for p in parts)), "white")
y = 0
for part in parts:
    out.paste(part, (0, y))
    y += part.height
out.resize((910, int(out.height * 0.7)), Image.LANCZOS).save("docs/figures/tensorboard.png", optimize=True)
PYEOF
