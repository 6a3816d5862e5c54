"""Atomic writes: stale temporaries of killed runs go, exactly matched (no glob), and what is written
follows the umask (issue 10)."""

import os
import subprocess
import sys

import pytest

from avavla.utils.io import atomic_dir, atomic_write_text, recover_interrupted_swap, remove_stale_temps, temp_targets


@pytest.fixture
def dead_pid() -> int:
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


@pytest.fixture
def umask():
    def set_mask(mask: int) -> None:
        os.umask(mask)

    saved = os.umask(0o022)
    yield set_mask
    os.umask(saved)


def test_stale_temporaries_of_killed_runs_are_removed(tmp_path, dead_pid):
    stale = [f".bc.tmp-{dead_pid}-a1b2c3_d", f".bc.old-{dead_pid}", ".bc.tmp-abcd1234"]  # last: before pids
    live = [f".bc.tmp-{os.getppid()}-k2j3h4g5"]  # another process is writing it right now
    bystanders = [
        "bc",
        ".bcd.tmp-1-abcdefgh",
        ".bc.tmp-x.old-5",
        ".bc.tmp-5.tmp-7-abcdefgh",
        ".bc.partial",
        ".bc.tmp-",
        ".bc.old-12a",
    ]
    for name in stale + live + bystanders:
        (tmp_path / name).mkdir()
    (tmp_path / f".bc.tmp-{dead_pid}-zz9y8x7w").write_text("a killed atomic_write_text")
    removed = remove_stale_temps(tmp_path / "bc")
    assert sorted(p.name for p in removed) == sorted([*stale, f".bc.tmp-{dead_pid}-zz9y8x7w"])
    assert sorted(os.listdir(tmp_path)) == sorted(live + bystanders)


@pytest.mark.parametrize("name", ["b[c]", "b?", "*"])
def test_a_glob_character_in_the_name_matches_nothing_else(tmp_path, dead_pid, name):
    for other in ("bc", "bx", "run"):
        (tmp_path / f".{other}.old-{dead_pid}").mkdir()
        (tmp_path / f".{other}.tmp-{dead_pid}-abcdefgh").mkdir()
    assert not recover_interrupted_swap(tmp_path / name)  # glob(".b[c].old-*") would have taken .bc.old-N
    assert remove_stale_temps(tmp_path / name) == []
    assert len(os.listdir(tmp_path)) == 6
    (tmp_path / f".{name}.old-{dead_pid}").mkdir()
    assert recover_interrupted_swap(tmp_path / name) and (tmp_path / name).is_dir()


@pytest.mark.parametrize("mask", [0o022, 0o027, 0o077])
def test_written_folders_and_files_follow_the_umask(tmp_path, umask, mask):
    umask(mask)
    with atomic_dir(tmp_path / "ckpt") as tmp:
        (tmp / "weights").write_bytes(b"w")
    atomic_write_text(tmp_path / "ckpt" / "config.json", "{}")
    assert (tmp_path / "ckpt").stat().st_mode & 0o777 == 0o777 & ~mask  # mkdtemp alone gives 0700
    assert (tmp_path / "ckpt" / "config.json").stat().st_mode & 0o777 == 0o666 & ~mask  # mkstemp: 0600
    assert (tmp_path / "ckpt" / "weights").stat().st_mode & 0o777 == 0o666 & ~mask


def test_a_swap_leaves_no_temporaries(tmp_path):
    for text in ("first", "second"):
        with atomic_dir(tmp_path / "ckpt") as tmp:
            (tmp / "f").write_text(text)
    assert os.listdir(tmp_path) == ["ckpt"] and (tmp_path / "ckpt" / "f").read_text() == "second"


def test_temp_targets_names_what_atomic_temporaries_belong_to(tmp_path):
    for name in (".iter_0003.tmp-123-abc_9", ".iter_0005.old-77", ".a.b.tmp-5-xyz", "iter_0001", ".hidden", ".c.tmp-x"):
        (tmp_path / name).mkdir()
    assert temp_targets(tmp_path) == {"iter_0003", "iter_0005", "a.b"}
    assert temp_targets(tmp_path / "absent") == set()
