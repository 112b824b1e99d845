#!/usr/bin/env bash
# Make sure a Dr.Jit-usable LLVM (Debian's libllvm19) is on the machine.
# Dr.Jit 1.5 aborts with Debian 12's LLVM 15 and refuses LLVM 14 (docs/design.md §7).
set -euo pipefail
if ls /usr/lib/*/libLLVM.so.19* /usr/lib/*/libLLVM-19.so >/dev/null 2>&1; then exit 0; fi
if [ "$(id -u)" != 0 ] || ! command -v apt-get >/dev/null; then
    echo "error: libLLVM 19 not found; install Debian's libllvm19 (apt-get install libllvm19)" \
         "or set DRJIT_LIBLLVM_PATH to a libLLVM >= 16" >&2
    exit 1
fi
apt-get update -qq
DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libllvm19 >/dev/null
