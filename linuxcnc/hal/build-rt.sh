#!/usr/bin/env bash
# Builds the realtime HAL component encoder_estimator.so (encoder_estimator.comp;
# into the current directory, or $OUT_DIR)
# against the C library libencoder_estimator.so, and with --install copies it
# into LinuxCNC's module directory (root).
#
#   linuxcnc/hal/build-rt.sh [--install] [--static] [LIBDIR]
#
# LIBDIR holds libencoder_estimator.so, or with --static libencoder_estimator.a
# (default: the workspace's target/release; /usr/lib when the Debian package is
# installed).
#
# --static links the library's archive into the module: a self-contained
# encoder_estimator.so (3.5 MB without debug info) that needs nothing but libc
# and libgcc_s at loadrt, and that a later cargo build cannot change under it;
# only the rtapi entry points are exported (Makefile.modinc's version script),
# so the library's ee_* symbols cannot meet another copy's in rtapi_app.
#
# Without --static the module is linked with
# --no-as-needed -lencoder_estimator and an rpath to LIBDIR, so that rtapi_app
# finds the library at `loadrt` without LD_LIBRARY_PATH (rtapi_app is setuid in
# some installations and would ignore it). An installed /usr/lib copy needs no
# rpath; LIBDIR=/usr/lib gives the same line. Moving or rebuilding the library
# in LIBDIR changes what the module loads: install a copy for a machine.
#
# halcompile alone finds the header only beside the .comp or installed
# (/usr/include, the Debian package): the Makefile it writes sets EXTRA_CFLAGS
# itself. With the header installed, the issue's line works as it is:
#   LDFLAGS="-L<dir> -Wl,--no-as-needed -lencoder_estimator -Wl,-rpath,<dir>" halcompile --install encoder_estimator.comp
# This script does halcompile's two steps itself, for a checkout: --preprocess
# to C, then LinuxCNC's Makefile.modinc, with include/ and LDFLAGS added.
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
root="$(cd "$here/../.." && pwd)"
install=0
static=0
while [ $# -gt 0 ]; do
    case "$1" in
        --install) install=1; shift ;;
        --static) static=1; shift ;;
        *) break ;;
    esac
done
libdir="${1:-$root/target/release}"
libdir="$(cd "$libdir" && pwd)"
lib="$libdir/libencoder_estimator.$([ "$static" = 1 ] && echo a || echo so)"
[ -e "$lib" ] || {
    echo "build-rt.sh: no $lib (cargo build --release -p encoder-estimator-c)" >&2
    exit 1
}
include="$root/include"
[ -e "$include/encoder_estimator.h" ] || include=/usr/include
modinc="$(halcompile --print-modinc)"
out="${OUT_DIR:-$PWD}"   # like halcompile --compile: the current directory
tmp="$(mktemp -d)"
trap 'rm -rf "$tmp"' EXIT
cp "$here/encoder_estimator.comp" "$tmp/"
(cd "$tmp" && halcompile --preprocess encoder_estimator.comp >/dev/null)
cat >"$tmp/Makefile" <<MK
obj-m += encoder_estimator.o
include $modinc
EXTRA_CFLAGS += -I$include -Wall -Wno-unused-function
MK
if [ "$static" = 1 ]; then
    # Makefile.modinc puts LDFLAGS before the object: name the calls the
    # component makes (-u) so that the archive's members holding them are
    # taken; --gc-sections drops the rest (the shared-memory client).
    undef=""
    for f in $(grep -o '\bee_[a-z_]*(' "$here/encoder_estimator.comp" | tr -d '(' | sort -u); do
        undef="$undef -Wl,-u,$f"
    done
    # The archive's system libraries: capi/encoder-estimator.pc's Libs.private.
    make -s -C "$tmp" modules LDFLAGS="$undef $lib -lgcc_s -lutil -lrt -lpthread -ldl -Wl,--gc-sections"
    strip --strip-debug "$tmp/encoder_estimator.so"
else
    rpath=""
    [ "$libdir" = /usr/lib ] || [ "$libdir" = /usr/lib/x86_64-linux-gnu ] || rpath="-Wl,-rpath,$libdir"
    make -s -C "$tmp" modules LDFLAGS="-L$libdir -Wl,--no-as-needed -lencoder_estimator $rpath"
fi
cp "$tmp/encoder_estimator.so" "$out/encoder_estimator.so"
echo "build-rt.sh: $out/encoder_estimator.so ($lib)"
if [ "$install" = 1 ]; then
    moddir="$(sed -n 's/^RTLIBDIR := //p' "$modinc" | tail -1)"
    install -m 644 "$out/encoder_estimator.so" "$moddir/"
    echo "build-rt.sh: installed $moddir/encoder_estimator.so"
fi
