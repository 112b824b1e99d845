"""Find an LLVM shared library that Dr.Jit's LLVM backend can use, before Dr.Jit is imported.

Dr.Jit 1.5 aborts the whole process (``Cannot select: fminimum``) with LLVM 15 and refuses
LLVM 14, so the library must be chosen explicitly: Dr.Jit reads ``DRJIT_LIBLLVM_PATH`` only
when it is first imported.
"""
from __future__ import annotations

import glob
import os
import re
import sys

MIN_MAJOR = 16  # 15 aborts the process, 14 is refused; 19 is the one checked here
SEARCH_GLOBS = (
    "/usr/lib/*/libLLVM*.so*",
    "/usr/lib/llvm-*/lib/libLLVM*.so*",
    "/usr/lib64/libLLVM*.so*",
    "/usr/local/lib/libLLVM*.so*",
)
INSTALL_HINT = (
    "install Debian's libllvm19 ('apt-get install libllvm19', which `make setup` does) "
    f"or set DRJIT_LIBLLVM_PATH to a libLLVM.so of version >= {MIN_MAJOR}"
)


class LLVMNotFoundError(RuntimeError):
    """No LLVM library usable by Dr.Jit's LLVM backend was found."""


def llvm_major(path: str) -> int | None:
    """Major version encoded in a libLLVM file name (``libLLVM-19.so``, ``libLLVM.so.19.1``)."""
    m = re.search(r"libLLVM(?:-|\.so\.)(\d+)", os.path.basename(path))
    return int(m.group(1)) if m else None


def find_llvm(globs=SEARCH_GLOBS) -> str:
    """Path of the newest libLLVM of major version >= MIN_MAJOR matching ``globs``."""
    found = sorted(
        ((llvm_major(p), p) for g in globs for p in glob.glob(g) if os.path.isfile(p)),
        key=lambda mp: (mp[0] or 0, mp[1]),
    )
    usable = [p for major, p in found if major is not None and major >= MIN_MAJOR]
    if not usable:
        seen = ", ".join(sorted({os.path.basename(p) for _, p in found})) or "none"
        raise LLVMNotFoundError(f"no usable LLVM for Dr.Jit (found: {seen}); {INSTALL_HINT}")
    return usable[-1]


def select_llvm(environ=os.environ, globs=SEARCH_GLOBS) -> str:
    """Set ``DRJIT_LIBLLVM_PATH`` (unless a usable one is set) and return the path chosen.

    Raises LLVMNotFoundError with install instructions instead of letting Dr.Jit abort.
    """
    given = environ.get("DRJIT_LIBLLVM_PATH")
    if given:
        major = llvm_major(os.path.realpath(given)) or llvm_major(given)
        if not os.path.isfile(given):
            raise LLVMNotFoundError(f"DRJIT_LIBLLVM_PATH={given} does not exist; {INSTALL_HINT}")
        if major is not None and major < MIN_MAJOR:
            raise LLVMNotFoundError(
                f"DRJIT_LIBLLVM_PATH={given} is LLVM {major}, which Dr.Jit cannot use; {INSTALL_HINT}")
        return given
    if "drjit" in sys.modules:
        raise LLVMNotFoundError(
            "drjit was imported before epi_scatter without DRJIT_LIBLLVM_PATH; import epi_scatter "
            f"first or set the variable yourself ({INSTALL_HINT})")
    path = find_llvm(globs)
    environ["DRJIT_LIBLLVM_PATH"] = path
    return path
