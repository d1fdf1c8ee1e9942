#!/bin/sh
# Builds the firmware for the PC (software in the loop) and the codec check into OUT (default
# build/firmware): OUT/tdcr_sil (firmware/host/sil.cpp) and OUT/host_test (firmware/host_test.cpp).
# CXX picks the compiler (default g++). Each binary is written beside its final name and renamed,
# so test workers building at once never run a half-written one.
set -eu
here=$(cd "$(dirname "$0")" && pwd)
fw=$(dirname "$here")
out=${1:-build/firmware}
cxx=${CXX:-g++}
flags="-std=c++17 -O1 -Wall -Wextra -Werror"
mkdir -p "$out"
tmp="$out/.tmp.$$"
trap 'rm -f "$tmp.sil" "$tmp.codec"' EXIT
$cxx $flags -I "$here" -I "$fw/tdcr_controller" -include Arduino.h \
    -x c++ "$fw/tdcr_controller/tdcr_controller.ino" -x none "$here/sil.cpp" -lrt -o "$tmp.sil"
$cxx $flags -I "$fw/tdcr_controller" "$fw/host_test.cpp" -o "$tmp.codec"
mv -f "$tmp.sil" "$out/tdcr_sil"
mv -f "$tmp.codec" "$out/host_test"
