#!/bin/sh
# The README's preview images: the twill of the README's `clvox prep` example
# (--repeats 2 --profile plies --twist 3), an overview and a close-up, 480x270 PNG.
# Run from anywhere: sh docs/images/make_previews.sh [path/to/clvox]
set -e
cd "$(dirname "$0")/../.."
CLVOX=${1:-.venv/bin/clvox}
LOAD="examples/scenes/twill.wif --repeats 2 --profile plies --twist 3 --size 480x270"
$CLVOX preview $LOAD -o docs/images/preview-twill-overview.png
$CLVOX preview $LOAD --eye 4 2.5 3.2 --target 8 7 0 --up 0 0 1 --fov 30 -o docs/images/preview-twill-close.png
