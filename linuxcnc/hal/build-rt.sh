#!/usr/bin/env bash
# Builds the realtime HAL component encoder_estimator.so (encoder_estimator.comp)
# against the C library libencoder_estimator.so, and with --install copies it
# into LinuxCNC's module directory (root).
#
#   linuxcnc/hal/build-rt.sh [--install] [LIBDIR]
#
# LIBDIR holds libencoder_estimator.so (default: the workspace's target/release;
# /usr/lib when the Debian package is installed). The module is linked with
# --no-as-needed -lencoder_estimator and an rpath to LIBDIR, so that rtapi_app
# finds the library at `loadrt` without LD_LIBRARY_PATH (rtapi_app is setuid in
# some installations and would ignore it). An installed /usr/lib copy needs no
# rpath; LIBDIR=/usr/lib gives the same line. Moving or rebuilding the library
# in LIBDIR changes what the module loads: install a copy for a machine.
#
# halcompile --compile alone cannot be used: the Makefile it writes sets
# EXTRA_CFLAGS itself, so the header's directory could not be added. This
# script does halcompile's two steps itself: --preprocess to C, then LinuxCNC's
# Makefile.modinc, with the include directory and LDFLAGS added.
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
root="$(cd "$here/../.." && pwd)"
install=0
if [ "${1:-}" = "--install" ]; then install=1; shift; fi
libdir="${1:-$root/target/release}"
libdir="$(cd "$libdir" && pwd)"
[ -e "$libdir/libencoder_estimator.so" ] || {
    echo "build-rt.sh: no libencoder_estimator.so in $libdir (cargo build --release -p encoder-estimator-c)" >&2
    exit 1
}
include="$root/include"
[ -e "$include/encoder_estimator.h" ] || include=/usr/include
modinc="$(halcompile --print-modinc)"
out="${OUT_DIR:-$here}"
tmp="$(mktemp -d)"
trap 'rm -rf "$tmp"' EXIT
cp "$here/encoder_estimator.comp" "$tmp/"
(cd "$tmp" && halcompile --preprocess encoder_estimator.comp >/dev/null)
cat >"$tmp/Makefile" <<MK
obj-m += encoder_estimator.o
include $modinc
EXTRA_CFLAGS += -I$include -Wall -Wno-unused-function
MK
rpath=""
[ "$libdir" = /usr/lib ] || [ "$libdir" = /usr/lib/x86_64-linux-gnu ] || rpath="-Wl,-rpath,$libdir"
make -s -C "$tmp" modules LDFLAGS="-L$libdir -Wl,--no-as-needed -lencoder_estimator $rpath"
cp "$tmp/encoder_estimator.so" "$out/encoder_estimator.so"
echo "build-rt.sh: $out/encoder_estimator.so (library $libdir)"
if [ "$install" = 1 ]; then
    moddir="$(sed -n 's/^RTLIBDIR := //p' "$modinc" | tail -1)"
    install -m 644 "$out/encoder_estimator.so" "$moddir/"
    echo "build-rt.sh: installed $moddir/encoder_estimator.so"
fi
