"""One ``pvbench render`` per dataset folder at a time; a lock left by a dead process blocks nothing."""

from __future__ import annotations

import signal
import subprocess
import sys
import textwrap

import pytest

from pvbench.cli import main
from pvbench.errors import PvbenchError
from pvbench.render.generate import folder_lock, lock_path
from helpers import tree_digest

TINY = ["render", "--objects", "duck", "--occlusion", "0.3", "--count", "1", "--split", "train",
        "--size", "320x240", "--no-check"]


def _holder(out) -> subprocess.Popen:
    """Another process holding ``out``'s lock, as a running ``pvbench render`` does, until its stdin closes."""
    code = textwrap.dedent(f"""
        import sys
        from pathlib import Path
        from pvbench.render.generate import folder_lock
        with folder_lock(Path({str(out)!r})):
            print("locked", flush=True)
            sys.stdin.read()
    """)
    proc = subprocess.Popen([sys.executable, "-c", code], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "locked"
    return proc


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("lock") / "ds"
    assert main([*TINY, "--out", str(out)]) == 0
    return out


@pytest.mark.parametrize("overwrite", [False, True])
def test_second_render_on_a_locked_folder_is_refused_and_touches_nothing(dataset, overwrite, capsys):
    before = tree_digest(dataset)
    holder = _holder(dataset)
    try:
        capsys.readouterr()
        extra = ["--occlusion", "0.5", "--overwrite"] if overwrite else ["--count", "3"]
        assert main([*TINY, "--out", str(dataset), *extra]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("pvbench render: error: ")
        assert str(dataset) in err[0] and "another pvbench render is writing this folder" in err[0]
    finally:
        holder.stdin.close()
        holder.wait(timeout=30)
    assert tree_digest(dataset) == before


def test_lock_is_held_for_the_whole_job_and_released_after(tmp_path):
    out = tmp_path / "ds"
    with folder_lock(out) as path:
        assert path == lock_path(out) and path.parent == tmp_path and not out.exists()
        with pytest.raises(PvbenchError, match="another pvbench render is writing this folder"):
            with folder_lock(tmp_path / "." / "ds"):  # another spelling of the same folder
                pass
    with folder_lock(out):  # released
        pass


def test_lock_file_of_a_killed_process_does_not_block(tmp_path):
    out = tmp_path / "ds"
    holder = _holder(out)
    holder.send_signal(signal.SIGKILL)
    holder.wait(timeout=30)
    assert lock_path(out).exists()  # left behind
    assert main([*TINY, "--out", str(out)]) == 0
    assert (out / "train" / "000000" / "rgb" / "000000.png").is_file()
    assert not any(p.name.endswith(".lock") for p in out.rglob("*"))  # the lock is not part of the dataset
