import subprocess
import sys

import numpy as np

from facexfer import GenericModel, ict
from facexfer.cli import main


def test_ict_build_from_source(ict_dir, ict_generic, tmp_path, capsys):
    out = tmp_path / "models" / "generic.npz"
    assert main(["ict", "build", "--source", str(ict_dir), "-o", str(out)]) == 0
    g = GenericModel.load(out)
    assert np.array_equal(g.neutral.V, ict_generic.neutral.V) and g.expression_names == ict_generic.expression_names
    captured = capsys.readouterr()
    assert "read 53 ICT expressions" in captured.err and "wrote" in captured.out


def test_ict_build_narrow(ict_dir, tmp_path):
    out = tmp_path / "narrow.npz"
    assert main(["ict", "build", "--source", str(ict_dir), "--region", "narrow", "-o", str(out)]) == 0
    assert GenericModel.load(out).neutral.n_vertices == ict.REGIONS["narrow"] + 1


def test_error_is_one_line_and_nonzero(tmp_path, capsys):
    assert main(["ict", "build", "--source", str(tmp_path / "missing"), "-o", str(tmp_path / "g.npz")]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("facexfer: error:") and "missing: no such folder" in err[0]
    assert not (tmp_path / "g.npz").exists()


def test_module_entry_point_help():
    result = subprocess.run([sys.executable, "-m", "facexfer", "--help"], capture_output=True, text=True)
    assert result.returncode == 0 and "ict" in result.stdout and "demo" in result.stdout


def test_demo_writes_the_generic(ict_dir, tmp_path, capsys):
    assert main(["demo", "-o", str(tmp_path / "demo"), "--ict-dir", str(ict_dir)]) == 0
    assert GenericModel.load(tmp_path / "demo" / "generic.npz").neutral.n_vertices == 11248
