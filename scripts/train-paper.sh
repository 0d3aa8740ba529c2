#!/usr/bin/env bash
# Trains the shipped XFeat heads' architecture at the paper's sizes (supergf-sparse-xfeat-paper-sized,
# supergf-dense-xfeat-paper-sized: width 512, 640x480; the sparse head 512 slots refined 6 times) with
# the three stages of the shipped XFeat heads (docs/training.md): the training town, then the town
# beside views of real photographs, then the closed-form last stage (the sparse head's slots
# readout, the dense head's token centring and whitening). Then it runs the real-image checks and the validation town on each result. Made for a
# GPU host (device=auto); it runs unchanged on a CPU, only slower.
#
#   scripts/train-paper.sh OUT [key=value ...]     the overrides go to every `supergf train`
#                                                  (not dataset, init_weights, out_dir, cache_dir;
#                                                  the last stage keeps epochs=0)
#
# OUT/town-train-640   the training town (rendered unless TOWN names one)
# OUT/town-val-640     the validation town (rendered unless VAL_TOWN names one)
# OUT/photo-views-640  views of the texture pack's photographs (rendered unless VIEWS names them)
# OUT/train-<preset>/, OUT/train-<preset>-photos/, OUT/train-<preset>-{slots,whiten}/
#                      each stage's checkpoints, best.safetensors, metrics.jsonl, curves.png (a rerun
#                      resumes); the last stage's best.safetensors is the candidate -paper-sized file
# OUT/real-<preset>/   real.txt: the real-image checks REAL_CHECKS (default: all; needs SHARED, default ../shared)
# OUT/val-<preset>/    recall.txt and recall.json on the validation town
# OUT/cache           the stages' feature caches (one file per dataset and head kind)
set -euo pipefail
out=${1:?usage: scripts/train-paper.sh OUT [key=value ...]}
shift
shared=${SHARED:-$(cd "$(dirname "$0")/.." && pwd)/../shared}
supergf=${SUPERGF:-supergf}
town=${TOWN:-$out/town-train-640}
val_town=${VAL_TOWN:-$out/town-val-640}
views=${VIEWS:-$out/photo-views-640}
read -r -a checks <<< "${REAL_CHECKS:-corridor corridor-night corridor-tiny photos-night}"
if [ -z "${TOWN:-}" ]; then
  $supergf synth --preset town-train --seed 1 --size 640x480 --textures "$shared/textures" --out "$town"
fi
if [ -z "${VAL_TOWN:-}" ]; then
  $supergf synth --preset town-val --seed 7 --size 640x480 --textures "$shared/textures" --out "$val_town"
fi
if [ -z "${VIEWS:-}" ]; then
  $supergf synth-views --textures "$shared/textures" --size 640x480 --out "$views"
fi

yaml() {  # a path as a single-quoted YAML string, for a key=value override
  local quote="'"
  printf "'%s'" "${1//$quote/$quote$quote}"
}

stage() {  # stage CONFIG RUN [key=value ...]: one `supergf train` into RUN, resumed where RUN has a checkpoint
  local config=$1 run=$2
  shift 2
  local resume=()
  [ -f "$run/checkpoint.safetensors" ] && resume=(--resume)
  $supergf train --config "$config" --no-progress ${resume[@]+"${resume[@]}"} "$@" \
                 out_dir="$(yaml "$run")" cache_dir="$(yaml "$out/cache")"
}

town_only="dataset=$(yaml "$town")"
both="dataset=[$(yaml "$town"), $(yaml "$views")]"
for preset in supergf-sparse-xfeat-paper-sized supergf-dense-xfeat-paper-sized; do
  case $preset in
    supergf-sparse-*) last=slots ;;
    *) last=whiten ;;
  esac
  first="$out/train-$preset"
  # the script's keys come after the caller's overrides, so the stages stay chained
  stage "$preset.yaml" "$first" "$@" "$town_only"
  stage "$preset-photos.yaml" "$first-photos" "$@" "$both" init_weights="$(yaml "$first/best.safetensors")"
  stage "$preset-$last.yaml" "$first-$last" "$@" "$both" init_weights="$(yaml "$first-photos/best.safetensors")" epochs=0
  weights="$first-$last/best.safetensors"
  $supergf eval-real --shared "$shared" --out "$out/real-$preset" --checks "${checks[@]}" \
                     --presets "$preset=$weights" netvlad-xfeat gem-xfeat
  $supergf eval-vpr --dataset "$val_town" --format synthetic --global "$preset" \
                    --global-weights "$weights" --out "$out/val-$preset"
done
