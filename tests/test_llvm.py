"""LLVM selection: a usable libLLVM is found, and a missing/unusable one gives a clear error."""
import os
import subprocess
import sys

import pytest

from epi_scatter.llvm import LLVMNotFoundError, find_llvm, llvm_major, select_llvm


@pytest.mark.parametrize("name, major", [("libLLVM-19.so", 19), ("libLLVM.so.19.1", 19),
                                         ("libLLVM-14.0.6.so.1", 14), ("libLLVM.so", None)])
def test_major_from_file_name(name, major):
    assert llvm_major("/usr/lib/x86_64-linux-gnu/" + name) == major


def test_finds_newest_usable(tmp_path):
    for n in ("libLLVM-14.so", "libLLVM-15.so", "libLLVM.so.19.1"):
        (tmp_path / n).write_bytes(b"")
    assert find_llvm([str(tmp_path / "libLLVM*")]).endswith("libLLVM.so.19.1")


def test_only_unusable_versions_is_a_clear_error(tmp_path):
    for n in ("libLLVM-14.so", "libLLVM-15.so"):
        (tmp_path / n).write_bytes(b"")
    with pytest.raises(LLVMNotFoundError, match=r"found: libLLVM-14.so, libLLVM-15.so\).*libllvm19"):
        find_llvm([str(tmp_path / "libLLVM*")])


def test_env_pointing_at_llvm15_is_refused(tmp_path):
    lib = tmp_path / "libLLVM-15.so"
    lib.write_bytes(b"")
    with pytest.raises(LLVMNotFoundError, match="LLVM 15, which Dr.Jit cannot use"):
        select_llvm({"DRJIT_LIBLLVM_PATH": str(lib)})
    with pytest.raises(LLVMNotFoundError, match="does not exist"):
        select_llvm({"DRJIT_LIBLLVM_PATH": str(tmp_path / "missing.so")})


def test_import_without_llvm_fails_with_message_not_abort(tmp_path):
    """A fresh interpreter pointed at LLVM 15 gets the error (exit 1), never Dr.Jit's abort."""
    lib = tmp_path / "libLLVM-15.so"
    lib.write_bytes(b"")
    env = dict(os.environ, DRJIT_LIBLLVM_PATH=str(lib))
    p = subprocess.run([sys.executable, "-c", "import epi_scatter"], env=env,
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 1
    assert "LLVMNotFoundError" in p.stderr and "apt-get install libllvm19" in p.stderr


def test_selected_llvm_is_in_use():
    import drjit as dr
    import epi_scatter  # noqa: F401
    assert llvm_major(os.path.realpath(os.environ["DRJIT_LIBLLVM_PATH"])) >= 16
    assert dr.has_backend(dr.JitBackend.LLVM)
