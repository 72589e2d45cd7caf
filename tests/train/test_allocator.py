"""Choosing the allocator of the command-line programs (train/allocator.py): when the
command re-executes with tcmalloc preloaded, when it runs unchanged, and (where the machine
has tcmalloc) that a re-executed process really has it mapped."""
import os
import subprocess
import sys
from pathlib import Path

import pytest

from train.allocator import (_REEXECUTED, SWITCH, TCMALLOC_SETTINGS, find_tcmalloc,
                             loaded_allocator, reexec_plan)

ROOT = Path(__file__).resolve().parents[2]
LIB = "/usr/lib/x86_64-linux-gnu/libtcmalloc_minimal.so.4"
ARGV = ["/venv/bin/python", "-m", "train.train", "--config", "configs/cpu.py"]


def test_reexec_preloads_the_library_and_keeps_the_command():
    argv, env = reexec_plan({"PATH": "/bin"}, ARGV, "/abs/venv/bin/python", LIB)
    assert argv == ["/abs/venv/bin/python", *ARGV[1:]]
    assert env["LD_PRELOAD"] == LIB and env["PATH"] == "/bin"
    # the child must not try again
    assert reexec_plan(env, ARGV, "/abs/venv/bin/python", LIB) is None


def test_tcmalloc_settings_are_defaults_the_caller_can_override():
    _, env = reexec_plan({}, ARGV, "py", LIB)
    assert env["TCMALLOC_RELEASE_RATE"] == "0"  # freed pages stay for the next step
    assert all(env[k] == v for k, v in TCMALLOC_SETTINGS.items())
    _, env = reexec_plan({"TCMALLOC_RELEASE_RATE": "2"}, ARGV, "py", LIB)
    assert env["TCMALLOC_RELEASE_RATE"] == "2"


def test_an_existing_preload_is_kept_after_tcmalloc():
    _, env = reexec_plan({"LD_PRELOAD": "/opt/libfoo.so"}, ARGV, "py", LIB)
    assert env["LD_PRELOAD"] == f"{LIB}:/opt/libfoo.so"


@pytest.mark.parametrize("environ, library", [
    ({SWITCH: "system"}, LIB),  # the user keeps glibc
    ({}, None),  # not installed: run as is
    ({"LD_PRELOAD": "/x/libtcmalloc.so.4"}, LIB),  # already there
])
def test_no_reexec(environ, library):
    assert reexec_plan(environ, ARGV, "py", library) is None


def test_unknown_switch_value_is_an_error_naming_the_variable():
    with pytest.raises(ValueError, match=SWITCH):
        reexec_plan({SWITCH: "jemalloc"}, ARGV, "py", LIB)


def test_find_tcmalloc_takes_the_first_pattern_that_matches(tmp_path):
    (tmp_path / "b").mkdir()
    (tmp_path / "b" / "libtcmalloc.so.4").write_bytes(b"")
    (tmp_path / "c").mkdir()
    (tmp_path / "c" / "libtcmalloc_minimal.so.4").write_bytes(b"")
    patterns = (str(tmp_path / "a" / "*.so.4"), str(tmp_path / "*" / "libtcmalloc*.so.4"))
    assert find_tcmalloc(patterns) == str(tmp_path / "b" / "libtcmalloc.so.4")
    assert find_tcmalloc((str(tmp_path / "none*"),)) is None


def test_loaded_allocator_reads_the_memory_map(tmp_path):
    maps = tmp_path / "maps"
    maps.write_text("7f0 r-xp 0 08:01 1 /usr/lib/x86_64-linux-gnu/libc.so.6\n")
    assert loaded_allocator(str(maps)) == "system"
    maps.write_text(maps.read_text() + f"7f1 r-xp 0 08:01 2 {LIB}\n")
    assert loaded_allocator(str(maps)) == "tcmalloc"
    assert loaded_allocator(str(tmp_path / "missing")) == "unknown"


CHILD = ("from train.allocator import use_tcmalloc, loaded_allocator; use_tcmalloc(); "
         "print(loaded_allocator())")


@pytest.mark.skipif(not sys.platform.startswith("linux") or find_tcmalloc() is None,
                    reason="tcmalloc is not installed (Debian/Ubuntu: apt-get install "
                           "libtcmalloc-minimal4)")
@pytest.mark.parametrize("switch, expected", [("tcmalloc", "tcmalloc"), ("system", "system")])
def test_the_command_runs_with_the_chosen_allocator(switch, expected):
    # a fresh command: not already preloaded, not itself a re-executed child
    env = {k: v for k, v in os.environ.items() if k not in ("LD_PRELOAD", _REEXECUTED)}
    env[SWITCH] = switch
    out = subprocess.run([sys.executable, "-c", CHILD], cwd=ROOT, env=env, check=True,
                         capture_output=True, text=True, timeout=60)
    assert out.stdout.split() == [expected], out.stderr
