#!/usr/bin/env bash
# Trains the paper's configuration (supergf-sparse-xfeat-paper, supergf-dense-xfeat-paper: width 512,
# 640x480; the sparse head 512 slots refined 6 times) with the recipe of the shipped heads, then runs
# the real-image checks and the validation town on each result. Made for a GPU host (device=auto);
# it runs unchanged on a CPU, only slower.
#
#   scripts/train-paper.sh OUT [key=value ...]     the overrides go to every `supergf train`
#
# OUT/town-train-640   the training town (rendered unless TOWN names one)
# OUT/train-<preset>/  checkpoints, best.safetensors, metrics.jsonl, curves.png (a rerun resumes)
# OUT/real-<preset>/   real.txt: the real-image checks REAL_CHECKS (default: all; needs SHARED, default ../shared)
# OUT/val-<preset>/    recall.txt on the validation town (VAL_TOWN, rendered unless given)
set -euo pipefail
out=${1:?usage: scripts/train-paper.sh OUT [key=value ...]}
shift
shared=${SHARED:-$(cd "$(dirname "$0")/.." && pwd)/../shared}
supergf=${SUPERGF:-supergf}
town=${TOWN:-$out/town-train-640}
val_town=${VAL_TOWN:-$out/town-val-640}
read -r -a checks <<< "${REAL_CHECKS:-corridor corridor-night corridor-tiny photos-night}"
if [ -z "${TOWN:-}" ]; then
  $supergf synth --preset town-train --seed 1 --size 640x480 --textures "$shared/textures" --out "$town"
fi
if [ -z "${VAL_TOWN:-}" ]; then
  $supergf synth --preset town-val --seed 7 --size 640x480 --textures "$shared/textures" --out "$val_town"
fi
for preset in supergf-sparse-xfeat-paper supergf-dense-xfeat-paper; do
  run="$out/train-$preset"
  resume=()
  [ -f "$run/checkpoint.safetensors" ] && resume=(--resume)
  $supergf train --config "$preset.yaml" --no-progress "${resume[@]}" dataset="$town" out_dir="$run" "$@"
  $supergf eval-real --shared "$shared" --out "$out/real-$preset" --checks "${checks[@]}" \
                     --presets "$preset=$run/best.safetensors" netvlad-xfeat gem-xfeat
  $supergf eval-vpr --dataset "$val_town" --format synthetic --global "$preset" \
                    --global-weights "$run/best.safetensors" --out "$out/val-$preset"
done
