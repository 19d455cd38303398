#!/usr/bin/env bash
# The interactive test in a GUI Blender: Debian trixie's `blender` (4.3) in a debootstrap
# chroot, under Xvfb, runs tests/blender/gui_modal.py (modal Match Selected, progress ticks,
# Esc cancels, a second run completes, undo, screenshots of the DiffuMatch sidebar tab grabbed from
# the X server). Needs root; ~1.2 GB the first time. DIFFUMATCH_GUI_ROOT reuses an existing chroot.
#   bash scripts/gui_test.sh [OUT_DIR]        (OUT_DIR/gui_results.json, gui_running.png, gui_done.png)
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
venv="${DIFFUMATCH_VENV:-$here/.venv}"
root="${DIFFUMATCH_GUI_ROOT:-/var/tmp/diffumatch-trixie}"
out="$(mkdir -p "${1:-$here/demo_out/gui}" && cd "${1:-$here/demo_out/gui}" && pwd)"
if [ ! -x "$root/usr/bin/blender" ]; then
  command -v debootstrap >/dev/null || { apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq debootstrap; }
  [ -x "$root/usr/bin/apt-get" ] || debootstrap --variant=minbase trixie "$root"
  chroot "$root" /bin/sh -c "apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends blender python3-numpy xvfb xauth"
fi
# the chroot sees the repo, the engine's venv and the Python that venv was made from at their own paths
engine_py="$venv/bin/python"
base_prefix="$("$engine_py" -c 'import sys; print(sys.base_prefix)')"
mounts=()
cleanup() { for ((i=${#mounts[@]}-1; i>=0; i--)); do umount -l "${mounts[$i]}" 2>/dev/null || true; done; }
trap cleanup EXIT
bind() { mkdir -p "$root$1"; mount --bind "$1" "$root$1"; mounts+=("$root$1"); }
mkdir -p "$root/proc" && mount -t proc proc "$root/proc" && mounts+=("$root/proc")
bind /dev
for p in "$here" "$(cd "$venv" && pwd -P)" "$base_prefix" "$out"; do bind "$p"; done
[ "$venv" = "$(cd "$venv" && pwd -P)" ] || { mkdir -p "$root$(dirname "$venv")"; ln -sfn "$(cd "$venv" && pwd -P)" "$root$venv"; }
"$engine_py" "$here/build.py" --out "$out/dist" --no-blender >/dev/null
zip="$(ls "$out"/dist/diffumatch-*.zip)"
rm -f "$out/gui_results.json"
chroot "$root" /usr/bin/env -i HOME=/root PATH=/usr/bin:/bin OMP_NUM_THREADS=1 DIFFUMATCH_CACHE=/tmp/dm-cache \
  BLENDER_USER_RESOURCES=/tmp/dm-blender-user timeout 300 xvfb-run -a -s "-screen 0 1600x1000x24" \
  blender --factory-startup --enable-event-simulate -noaudio -P "$here/tests/blender/gui_modal.py" -- \
  "$zip" "$engine_py" "$out" || true
test -f "$out/gui_results.json" || { echo "gui test: no results written" >&2; exit 1; }
python3 -c 'import json,sys; r=json.load(open(sys.argv[1])); [print(("ok  " if c["ok"] else "FAIL"), k, c["detail"][:200]) for k, c in r["checks"].items()]; sys.exit(0 if r["ok"] else 1)' "$out/gui_results.json"
