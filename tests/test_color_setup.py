"""Colour set-up: robust HSV ranges, sampling a rendered set-up, the profile library."""

from __future__ import annotations

import numpy as np
import pytest

from lapsight.calibration import color as cc
from lapsight.colors import PRESETS, hsv_range_center, in_hsv_range
from lapsight.rig import load_rig
from tests.conftest import cli, synth_static


def _pixels(h, s, v, n=2000, spread=(3, 10, 10), seed=0):
    rng = np.random.default_rng(seed)
    px = np.stack(
        [
            rng.normal(h, spread[0], n) % 180,
            rng.normal(s, spread[1], n),
            rng.normal(v, spread[2], n),
        ],
        axis=1,
    )
    px[:, 1:] = np.clip(px[:, 1:], 0, 255)
    return px.astype(np.uint8)


@pytest.mark.parametrize("h, wraps", [(110, False), (60, False), (2, True), (177, True)])
def test_ranges_hold_the_color_and_wrap_around_red(h, wraps):
    px = _pixels(h, 200, 160)
    st = cc.hsv_stats(px)
    assert (st.low[0] > st.high[0]) == wraps
    assert in_hsv_range(px, st.low, st.high).mean() >= 0.97
    assert abs(((st.mean[0] - h + 90) % 180) - 90) < 1.0
    # A colour 25 hue steps away is outside.
    other = _pixels((h + 25) % 180, 200, 160)
    assert in_hsv_range(other, st.low, st.high).mean() < 0.05


def test_too_few_pixels_is_an_error():
    with pytest.raises(cc.ColorError, match="sample a larger region"):
        cc.hsv_stats(np.zeros((5, 3), np.uint8))


def test_sampling_a_rendered_setup_recovers_the_band_colors(renderer, small_rig):
    from tests.test_render import POSES

    frames = [renderer.render(POSES[0], rng=np.random.default_rng(k))[0] for k in range(3)]
    stats = cc.sample_colors(frames, small_rig)
    for ins in small_rig.instruments:
        centre = np.array([hsv_range_center(*PRESETS[ins.marker.color])], np.uint8)
        st = stats[ins.name]
        # The rendered tape's own colour (shaded) is inside the measured range, and the range
        # is much narrower than the preset's hue span.
        assert in_hsv_range(np.array([[st.mean]], np.uint8), st.low, st.high).all()
        span = (st.high[0] - st.low[0]) % 180
        assert span < 25
        assert abs(int(st.mean[0]) - int(centre[0, 0])) <= 6
    pad = stats["pad"]
    assert 160 <= pad.mean[0] <= 179 and pad.n > 1000
    updated = cc.apply_to_rig(small_rig, stats)
    assert updated.instruments[0].marker.color is None
    assert updated.instruments[0].marker.hsv_low == stats["left"].low


def test_profiles_are_matched_by_the_nearest_pad_color(tmp_path):
    def profile(pad_mean):
        st = cc.ColorStats((0, 0, 0), (179, 255, 255), pad_mean, 100)
        return {"pad": st, "left": st}

    cc.save_profile(tmp_path, "daylight", profile((170.0, 60.0, 230.0)))
    cc.save_profile(tmp_path, "lab-led", profile((172.0, 110.0, 190.0)))
    cc.save_profile(tmp_path, "clinic", profile((5.0, 90.0, 200.0)))  # across hue 0
    (tmp_path / "broken.toml").write_text("not = [toml")
    lib = cc.load_profiles(tmp_path)
    assert sorted(lib) == ["clinic", "daylight", "lab-led"]
    assert cc.nearest_profile(lib, (171.0, 105.0, 195.0))[0] == "lab-led"
    assert cc.nearest_profile(lib, (178.0, 88.0, 202.0))[0] == "clinic"  # 7 hue steps, wrapped
    with pytest.raises(cc.ColorError, match="empty"):
        cc.nearest_profile({}, (0.0, 0.0, 0.0))
    with pytest.raises(cc.ColorError, match="plain file name"):
        cc.save_profile(tmp_path, "../x", profile((0.0, 0.0, 0.0)))


def test_colors_sample_command_writes_the_rig_and_a_profile(tmp_path, capsys):
    out = tmp_path / "s"
    synth_static(out, "640x360", 0.2, "--no-preview")
    video, rig, rig2, lib = (
        out / "video.avi",
        out / "rig.toml",
        tmp_path / "rig2.toml",
        tmp_path / "lib",
    )
    assert (
        cli(
            "colors",
            "sample",
            "--video",
            video,
            "--rig",
            rig,
            "--out",
            rig2,
            "--save-profile",
            "lab",
            "--profiles",
            lib,
        )
        == 0
    )
    r = load_rig(rig2)
    assert r.instruments[0].marker.color is None and r.pad.hsv_low is not None
    assert (lib / "lab.toml").exists()
    assert (
        cli(
            "colors",
            "match",
            "--video",
            video,
            "--rig",
            rig,
            "--profiles",
            lib,
            "--out",
            tmp_path / "rig3.toml",
        )
        == 0
    )
    assert "nearest profile 'lab'" in capsys.readouterr().out
    # A point off the image is a clear error.
    assert (
        cli(
            "colors",
            "sample",
            "--video",
            video,
            "--rig",
            rig,
            "--out",
            rig2,
            "--at",
            "left:5000,10",
        )
        == 1
    )
    assert "off the 640x360 image" in capsys.readouterr().err
