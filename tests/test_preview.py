"""save_before_after / the --preview CLI options: the PNG is written, decodes with an independent
reader, its halves differ exactly when the source moves, the overlay shows the alignment, and
bad inputs raise. All pictures share one splat size and panel size (one compiled render)."""

import numpy as np
import pytest

import splatreg
from splatreg import cli
from splatreg.core.types import RegisterResult
from splatreg.io import save_ply
from splatreg.pipelines.preview import before_after_image, half_columns, save_before_after, write_png
from splatreg.synthetic import make_pair

PIL = pytest.importorskip("PIL.Image")
PW, PH = 320, 240  # the CLI default, so every picture shares one compiled render


@pytest.fixture(scope="module")
def pair():
    return make_pair("asymmetric", 800, rotation_deg=35.0, seed=1)


def _read(path):
    with PIL.open(path) as im:
        assert im.mode == "RGB"
        return np.asarray(im)


def _halves(img):
    """The BEFORE / AFTER halves of the picture body (headings and legend excluded)."""
    left, right = half_columns(PW)
    body = img[22:-18].astype(float)
    return body[:, left], body[:, right]


def _overlay_saturation(half):
    """Mean colour saturation of 4x4-averaged overlay pixels of the first row's overlay panel:
    solid red / cyan areas (misaligned) are saturated, a red-cyan speckle (aligned) averages
    towards grey."""
    panel = half[:PH, PW + 6:2 * PW + 6] / 255.0
    blocks = panel[: PH // 4 * 4, : PW // 4 * 4].reshape(PH // 4, 4, PW // 4, 4, 3).mean((1, 3))
    ink = blocks.min(-1) < 0.9  # something drawn there
    sat = blocks.max(-1) - blocks.min(-1)
    return float(sat[ink].mean())


def test_png_written_halves_differ_and_overlay_shows_alignment(pair, tmp_path):
    target, source, T_gt = pair
    path = save_before_after(target, source, T_gt, tmp_path / "ba.png", width=PW, height=PH)
    img = _read(path)
    assert img.shape == (22 + 2 * PH + 6 + 18, 4 * PW + 24, 3)
    before, after = _halves(img)
    assert np.abs(before - after).mean() > 2.0
    assert _overlay_saturation(before) > 1.5 * _overlay_saturation(after)
    np.testing.assert_array_equal(img, before_after_image(target, source, T_gt, width=PW,
                                                          height=PH))


def test_identity_gives_identical_halves_and_many_sources(pair, tmp_path):
    target, source, T_gt = pair
    img = before_after_image(target, source, np.eye(4), width=PW, height=PH)
    before, after = _halves(img)
    np.testing.assert_array_equal(before, after)
    # a merge picture: the source split in two, each with its own transform
    n = len(source)
    parts = [source.subset(np.arange(n // 2)), source.subset(np.arange(n // 2, n))]
    many = before_after_image(target, parts, [T_gt, T_gt], width=PW, height=PH)
    np.testing.assert_array_equal(many, before_after_image(target, source, T_gt, width=PW,
                                                           height=PH))
    bare = before_after_image(target.replace(colors=None), source.replace(colors=None), T_gt,
                              width=PW, height=PH)
    assert np.abs(_halves(bare)[0] - _halves(bare)[1]).mean() > 2.0


def test_bad_inputs_raise(pair, tmp_path):
    target, source, T_gt = pair
    with pytest.raises(ValueError, match="does not exist"):
        save_before_after(target, source, T_gt, tmp_path / "nope" / "x.png", width=PW, height=PH)
    with pytest.raises(ValueError, match=r"\(4, 4\) transform"):
        before_after_image(target, source, np.eye(3))
    with pytest.raises(ValueError, match="2 \\(4, 4\\) transform"):
        before_after_image(target, [source, source], T_gt)
    with pytest.raises(ValueError, match="width"):
        before_after_image(target, source, T_gt, width=4)
    with pytest.raises(ValueError, match="source"):
        before_after_image(target, [], T_gt)
    with pytest.raises(ValueError, match="img"):
        write_png(tmp_path / "x.png", np.zeros((4, 4)))


def test_write_png_round_trip(tmp_path):
    img = np.random.default_rng(0).integers(0, 256, size=(7, 5, 3), dtype=np.uint8)
    np.testing.assert_array_equal(_read(write_png(tmp_path / "r.png", img)), img)


# --------------------------------------------------------------------------- CLI


@pytest.fixture
def plys(pair, tmp_path):
    target, source, T_gt = pair
    paths = [tmp_path / "target.ply", tmp_path / "source.ply"]
    save_ply(target, paths[0])
    save_ply(source, paths[1])
    return [str(p) for p in paths], T_gt


def test_cli_align_preview(plys, tmp_path, monkeypatch):
    (t, s), T_gt = plys
    monkeypatch.setattr(splatreg.pipelines.register, "register",
                        lambda *a, **k: RegisterResult(T=T_gt, converged=True, info={}))
    png = tmp_path / "align.png"
    assert cli.main(["align", t, s, "-o", str(tmp_path / "out.ply"), "--preview", str(png),
                     "--json"]) == 0
    before, after = _halves(_read(png))
    assert np.abs(before - after).mean() > 2.0


def test_cli_merge_preview(plys, tmp_path, monkeypatch):
    (t, s), T_gt = plys

    def fake_merge(gs, ref=0, progress=None, **kw):
        for i in range(len(gs)):
            if i != ref:
                progress(i, len(gs), RegisterResult(T=T_gt, scale=1.0, info={}))
        return gs[ref]

    monkeypatch.setattr(splatreg.pipelines.register, "merge", fake_merge)
    png = tmp_path / "merge.png"
    assert cli.main(["merge", t, s, "-o", str(tmp_path / "f.ply"), "--preview", str(png)]) == 0
    assert _read(png).shape[1] == 4 * PW + 24


def test_cli_preview_bad_folder_fails_before_registering(plys, tmp_path, monkeypatch, capsys):
    (t, s), _ = plys

    def boom(*a, **k):
        raise AssertionError("registration should not start")

    monkeypatch.setattr(splatreg.pipelines.register, "register", boom)
    code = cli.main(["align", t, s, "-o", str(tmp_path / "o.ply"), "--preview",
                     str(tmp_path / "missing" / "p.png")])
    assert code != 0 and "--preview" in capsys.readouterr().err
