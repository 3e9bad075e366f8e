#!/usr/bin/env bash
# Developer helper, not used by tests or CI: do two r2rgen binaries write the
# same datasets? Records five source bundles with the first binary, generates
# from them (and seven ablations / fill modes) with both, and compares a hash
# of every chunk and array header of each dataset (report.json and the
# preview, which hold paths and timings, are left out).
#   tools/same_datasets.sh OLD_BINARY NEW_BINARY [WORKDIR]
set -euo pipefail
old=$1 new=$2 dir=${3:-$(mktemp -d)}
mkdir -p "$dir/bundles"
record() { [ -d "$dir/bundles/$1" ] || "$old" sim record --task "$2" --camera "$3" --replays 1 --out "$dir/bundles/$1" >/dev/null; }
record pb_ext place_bottle exterior
record pb_wr place_bottle wrist
record bb_ext build_bridge exterior
record hc_ext hang_cup exterior
record gb_head grasp_box head
hash() { # BINARY NAME ARGS...
  local bin=$1 name=$2; shift 2
  rm -rf "$dir/out"
  "$bin" generate --layouts 1 --out "$dir/out/x.zarr" "$@" >/dev/null 2>&1 || { echo "$name FAILED"; return; }
  (cd "$dir/out/x.zarr" && find . -type f ! -name report.json ! -name '*.png' | sort | xargs sha256sum | sha256sum | cut -d' ' -f1)
}
runs=()
for b in pb_ext pb_wr bb_ext hc_ext gb_head; do runs+=("$b|--source $dir/bundles/$b"); done
for a in crop zbuffer fill env arm; do runs+=("pb_ext_$a|--source $dir/bundles/pb_ext --ablate $a"); done
runs+=("pb_ext_expand|--source $dir/bundles/pb_ext --fill expand" "bb_ext_expand|--source $dir/bundles/bb_ext --fill expand")
differ=0
for r in "${runs[@]}"; do
  name=${r%%|*}; read -r -a args <<< "${r#*|}"
  a=$(hash "$old" "$name" "${args[@]}"); b=$(hash "$new" "$name" "${args[@]}")
  if [ "$a" = "$b" ]; then echo "same    $name"; else echo "DIFFER  $name"; differ=1; fi
done
exit $differ
