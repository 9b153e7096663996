"""Progress lines: quiet by default, one line per stage, in order with what the program prints."""

import subprocess
import sys

import pytest

from facexfer import FacexferError
from facexfer.progress import as_progress


def test_quiet_by_default_and_timed_either_way(capsys):
    p = as_progress(False)
    with p.stage("a"):
        pass
    assert capsys.readouterr().err == "" and set(p.timings) == {"a"} and p.timings["a"] >= 0
    loud = as_progress(True)
    with loud.stage("b"):
        pass
    assert capsys.readouterr().err.startswith("[facexfer] b: ") and as_progress(loud) is loud
    # said as one thing, timed under a key that does not change with the request
    with loud.stage("transfer (3 expressions)", key="transfer"):
        pass
    assert capsys.readouterr().err.startswith("[facexfer] transfer (3 expressions): ") and "transfer" in loud.timings
    with pytest.raises(FacexferError, match="progress must be True, False or a facexfer.progress.Progress; got 'no'"):
        as_progress("no")  # a string would read as true


def test_lines_keep_their_place_among_stdout_when_both_go_to_one_pipe():
    # stdout into a pipe is block-buffered: without a flush, the progress line (stderr) would come first
    code = ("from facexfer.progress import Progress; print('before'); Progress(True).say('stage'); "
            "print('after')")
    out = subprocess.run([sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                         check=True, timeout=60).stdout.decode().splitlines()
    assert out == ["before", "[facexfer] stage", "after"]
