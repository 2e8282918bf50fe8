#!/bin/sh
# From a weaving draft to a path-traced image: plan, voxelize and export with `clvox prep`,
# then render with Mitsuba 3. About three minutes on two CPU cores (prep 10 s, the render the rest); run from anywhere:
#
#     sh examples/prep_and_render.sh [OUT_DIR [SIZE [SPP]]]     (default: runs/example 320x240 16)
#
# OUT_DIR (replaced if it exists) gets scene.xml + volumes/ (the Mitsuba 3 scene), preview.png
# (the quick slice preview), prep.json (the plan and timings) and render.exr / render.png.
# `clvox` is the one on PATH, else the repository's .venv/bin/clvox.
set -e
cd "$(dirname "$0")/.."
OUT="${1:-runs/example}"
SIZE="${2:-320x240}"
SPP="${3:-16}"
CLVOX=clvox
command -v clvox >/dev/null 2>&1 || CLVOX=.venv/bin/clvox
"$CLVOX" prep examples/scenes/twill.wif --repeats 2 --profile plies --twist 3 --size "$SIZE" -o "$OUT" --force
"$CLVOX" render "$OUT/scene.xml" --spp "$SPP" -o "$OUT/render.exr" --png
echo "images: $OUT/preview.png (slice preview), $OUT/render.png (Mitsuba 3)"
