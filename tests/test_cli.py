"""The command line: info / demo output, JSON, bad input (one stderr line, exit 2)."""
import json
import os
import subprocess
import sys

import numpy as np
import pytest
from conftest import SPLATS, require_data

from splatreg.cli import app as cli
from splatreg import synthetic as S


def run(capsys, *argv):
    rc = cli.main(list(argv))
    out, err = capsys.readouterr()
    return rc, out, err


def assert_one_error_line(rc, out, err, *needles):
    assert rc == 2 and out == ""
    lines = err.splitlines()
    assert len(lines) == 1 and lines[0].startswith("splatreg: error: "), err
    assert "Traceback" not in err
    for n in needles:
        assert n in lines[0], lines[0]


def test_parser_lists_subcommands_and_version(capsys):
    parser = cli.build_parser()
    sub = next(a for a in parser._actions if a.dest == "command")
    assert {"info", "demo"} <= set(sub.choices)
    rc, out, _ = run(capsys, "--version")
    assert rc == 0 and out.strip() == f"splatreg {__import__('splatreg').__version__}"
    rc, out, _ = run(capsys, "info", "--help")
    assert rc == 0 and "--json" in out


def test_info_json_matches_the_file_read_independently(capsys):
    from plyfile import PlyData

    path = require_data(SPLATS["donut"])
    rc, out, err = run(capsys, "info", str(path), "--json")
    assert rc == 0 and err == ""
    info = json.loads(out)
    v = PlyData.read(str(path))["vertex"].data
    xyz = np.stack([v["x"], v["y"], v["z"]], 1).astype(np.float64)
    assert info["count"] == len(v) == 45624
    np.testing.assert_allclose(info["bounds"]["min"], xyz.min(0), rtol=1e-6)
    np.testing.assert_allclose(info["bounds"]["max"], xyz.max(0), rtol=1e-6)
    np.testing.assert_allclose(info["centroid"], xyz.mean(0), rtol=1e-5, atol=1e-9)
    assert info["sh_degree"] == 0 and info["colors"] == "rgb" and info["log_scales"] is True
    op = np.asarray(v["opacity"], np.float64)
    assert info["opacity"]["raw"]["median"] == pytest.approx(np.median(op), rel=1e-6)
    assert info["opacity"]["sigmoid"]["mean"] == pytest.approx(np.mean(1 / (1 + np.exp(-op))),
                                                               rel=1e-5)
    lin = np.exp(np.stack([v[f"scale_{i}"] for i in range(3)], 1).astype(np.float64))
    assert info["scale"]["linear"]["median"] == pytest.approx(np.median(lin), rel=1e-5)
    assert info["scale"]["max_axis_median"] == pytest.approx(np.median(lin.max(1)), rel=1e-5)
    assert info["extra_properties"] == [] and info["nonfinite_rows"] == 0
    assert info["file_bytes"] == path.stat().st_size


def test_info_text_and_extra_properties(capsys):
    path = require_data(SPLATS["fruit"])
    rc, out, _ = run(capsys, "info", str(path))
    assert rc == 0
    assert "4,721" in out and "SH degree 3 (N, 16, 3)" in out
    assert "extras      nx, ny, nz, transform" in out
    rc, out, _ = run(capsys, "info", str(path), "--json")
    assert json.loads(out)["extra_properties"] == ["nx", "ny", "nz", "transform"]


def test_splat_info_on_known_synthetic_values():
    g = S.asymmetric_object(500, seed=0)
    info = cli.splat_info(g)
    m = np.asarray(g.means, np.float64)
    assert info["count"] == 500 and info["colors"] == "rgb" and info["log_scales"] is False
    np.testing.assert_allclose(info["bounds"]["extent"], np.ptp(m, 0), rtol=1e-12)
    alpha = 1 / (1 + np.exp(-np.asarray(g.opacities, np.float64)))
    assert info["opacity"]["sigmoid"]["min"] == pytest.approx(alpha.min())
    assert info["scale"]["linear"]["max"] == pytest.approx(float(np.asarray(g.scales).max()))
    bad = g.replace(means=np.asarray(g.means).copy())
    bad.means[3] = np.nan
    info = cli.splat_info(bad)
    assert info["nonfinite_rows"] == 1 and all(np.isfinite(info["bounds"]["min"]))
    json.dumps(info, allow_nan=False)  # strictly valid JSON


def test_demo_writes_pair_with_reported_ground_truth(capsys, tmp_path):
    from splatreg.io import load_ply

    out_dir = tmp_path / "demo"
    rc, out, err = run(capsys, "demo", "--out", str(out_dir), "--n", "1500", "--seed", "3",
                       "--transform", "sim3", "--scale", "1.25", "--json")
    assert rc == 0 and err == ""
    rep = json.loads(out)
    _, _, T_ref = S.make_pair("asymmetric", 1500, transform="sim3", scale=1.25, seed=3)
    np.testing.assert_allclose(rep["T_gt"], T_ref, atol=1e-12)
    assert rep["rotation_deg"] == pytest.approx(30.0) and rep["scale"] == pytest.approx(1.25)
    tgt, src = load_ply(out_dir / "target.ply"), load_ply(out_dir / "source.ply")
    assert len(tgt) == rep["n_target"] == 1500 and len(src) == rep["n_source"]
    T = np.asarray(rep["T_gt"])
    back = np.asarray(src.means, np.float64) @ T[:3, :3].T + T[:3, 3]
    assert np.abs(S.get_shape("asymmetric").sdf(back)).max() < 1e-5
    saved = json.loads((out_dir / "ground_truth.json").read_text())
    assert saved["T_gt"] == rep["T_gt"]
    # the demo registers and merges the pair end to end
    e = rep["registration"]["error"]
    assert e["rot_deg"] < 1.0 and e["scale_err"] < 0.01, e
    assert (out_dir / "fused.ply").exists() and (out_dir / "aligned.ply").exists()
    assert 0 < rep["n_fused"] < rep["n_target"] + rep["n_source"]


def test_demo_text_report(capsys, tmp_path):
    rc, out, _ = run(capsys, "demo", "--out", str(tmp_path), "--n", "800", "--rotation-deg",
                     "12.5", "--crop", "0.25", "--no-register")
    assert rc == 0
    assert "800 Gaussians" in out and "600 Gaussians" in out  # crop removed a quarter
    assert "rotation    12.5000 deg" in out and "T_gt (source -> target frame):" in out


@pytest.mark.parametrize("argv,needles", [
    (["info", "/no/such/file.ply"], ["no such file", "/no/such/file.ply"]),
    (["info"], ["path"]),
    ([], ["COMMAND"]),
    (["frobnicate"], ["invalid choice"]),
    (["demo", "--n", "0"], ["--n", "positive integer"]),
    (["demo", "--noise", "1.5"], ["--noise"]),
    (["demo", "--shape", "teapot"], ["--shape"]),
    (["demo", "--n", "50", "--scale", "2"], ["sim3"]),
])
def test_bad_input_one_line_exit_2(capsys, tmp_path, argv, needles):
    if argv[:1] == ["demo"]:
        argv += ["--out", str(tmp_path / "o")]
    assert_one_error_line(*run(capsys, *argv), *needles)


def test_bad_files_one_line_exit_2(capsys, tmp_path):
    junk = tmp_path / "junk.ply"
    junk.write_text("hello\n")
    assert_one_error_line(*run(capsys, "info", str(junk)), "junk.ply")
    assert_one_error_line(*run(capsys, "info", str(tmp_path)), "directory")
    blocker = tmp_path / "file"
    blocker.write_text("x")
    assert_one_error_line(*run(capsys, "demo", "--n", "50", "--out", str(blocker)), "exists")


def test_new_subcommands_register_through_COMMANDS(capsys, monkeypatch):
    calls = []

    def add_echo(sub):
        p = sub.add_parser("echo")
        p.add_argument("word")
        p.set_defaults(func=lambda a: calls.append(a.word) or 0)

    def add_boom(sub):
        p = sub.add_parser("boom")
        p.add_argument("kind")
        p.set_defaults(func=lambda a: (_ for _ in ()).throw(
            {"int": KeyboardInterrupt(), "bug": RuntimeError("bug")}[a.kind]))

    monkeypatch.setattr(cli, "COMMANDS", cli.COMMANDS + [add_echo, add_boom])
    assert cli.main(["echo", "hi"]) == 0 and calls == ["hi"]
    assert cli.main(["boom", "int"]) == 130
    with pytest.raises(RuntimeError):  # a genuine bug is not disguised as bad input
        cli.main(["boom", "bug"])


def test_python_dash_m_subprocess():
    path = require_data(SPLATS["kacytran"])
    ok = subprocess.run([sys.executable, "-m", "splatreg", "info", str(path), "--json"],
                        capture_output=True, text=True, timeout=120)
    assert ok.returncode == 0, ok.stderr
    info = json.loads(ok.stdout)
    assert info["count"] == 9080 and info["sh_degree"] == 3
    assert info["extra_properties"] == ["nx", "ny", "nz"]
    bad = subprocess.run([sys.executable, "-m", "splatreg", "info", str(path) + ".missing"],
                         capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and bad.stdout == ""
    assert len(bad.stderr.splitlines()) == 1 and bad.stderr.startswith("splatreg: error: ")


@pytest.mark.parametrize("fast", ["1", "0"])
def test_process_entry_ends_with_complete_output_and_status(fast):
    """``splatreg.cli.run`` (the script / ``python -m`` entry) flushes the output and keeps the
    exit status; it skips the interpreter's shutdown (``atexit`` hooks) unless
    ``SPLATREG_FAST_EXIT=0``."""
    path = require_data(SPLATS["kacytran"])
    code = ("import atexit, sys; atexit.register(lambda: print('atexit ran', file=sys.stderr));"
            "from splatreg.cli import run; run(sys.argv[1:])")
    env = dict(os.environ, SPLATREG_FAST_EXIT=fast)
    for argv, status in (([str(path), "--json"], 0), ([str(path) + ".missing"], 2)):
        p = subprocess.run([sys.executable, "-c", code, "info", *argv], capture_output=True,
                           text=True, timeout=120, env=env)
        assert p.returncode == status, p.stderr
        assert ("atexit ran" in p.stderr) == (fast == "0")
        if status == 0:
            assert json.loads(p.stdout)["count"] == 9080  # every byte of the report arrived
        else:
            assert p.stdout == "" and "splatreg: error: " in p.stderr


def test_align_and_merge_commands(capsys, tmp_path):
    t, s, T_gt = S.make_pair("asymmetric", 1500, rotation_deg=40.0, seed=5)
    from splatreg.io import save_ply

    save_ply(t, tmp_path / "t.ply")
    save_ply(s, tmp_path / "s.ply")
    rc, out, err = run(capsys, "align", str(tmp_path / "t.ply"), str(tmp_path / "s.ply"),
                       "-o", str(tmp_path / "a.ply"), "--json")
    assert rc == 0 and "registering" in err  # progress on stderr, JSON on stdout
    res = json.loads(out)
    assert S.pose_error(np.asarray(res["T"]), T_gt)["rot_deg"] < 1.0
    assert (tmp_path / "a.ply").exists()
    rc, out, err = run(capsys, "merge", str(tmp_path / "t.ply"), str(tmp_path / "s.ply"),
                       "-o", str(tmp_path / "f.ply"), "--transform", "se3", "--json")
    assert rc == 0 and json.loads(out)["n_out"] < 3000
    rc, _, err = run(capsys, "align", str(tmp_path / "t.ply"), str(tmp_path / "nope.ply"),
                     "-o", str(tmp_path / "x.ply"))
    lines = err.splitlines()  # the progress line ends (" failed"), then the error line
    assert rc == 2 and len(lines) == 2 and lines[0].endswith(" failed")
    assert lines[1].startswith("splatreg: error: ") and "nope.ply" in lines[1]
