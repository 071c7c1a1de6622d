"""`lapsight track` as a user meets it: a trajectory from a video or an image folder, bad frames
reported and skipped, every good frame written."""

from __future__ import annotations

import re

import cv2
import numpy as np
import pytest

from lapsight.cli import main
from lapsight.formats import read_trajectory, read_truth
from lapsight.rig import load_rig, save_rig
from tests.conftest import synth_static

FRAMES = 12  # 0.48 s at 25 fps


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    out = tmp_path_factory.mktemp("track")
    synth_static(out, "640x360", 0.48, "--no-preview")
    return out


def test_track_writes_the_trajectory_and_overlay(session, tmp_path):
    traj, ov = tmp_path / "traj.csv", tmp_path / "ov.mp4"
    assert (
        main(
            [
                "track",
                str(session / "video.avi"),
                "--rig",
                str(session / "rig.toml"),
                "--out",
                str(traj),
                "--overlay",
                str(ov),
            ]
        )
        == 0
    )
    t = read_trajectory(traj)
    assert len(t) == 2 * FRAMES
    assert list(t.instruments) == ["left", "right"]
    assert (t.status == "detected").mean() >= 0.9
    truth = read_truth(session / "truth.csv")
    # The tips in 3D: at 640x360 the band is ~5 px wide, so depth (z here) is the weak axis;
    # the figures at 1920x1080 are `lapsight bench accuracy`'s.
    tip_err = np.abs(t.xyz_mm - truth.tip_mm)
    assert np.isfinite(tip_err).all()
    assert np.median(tip_err, axis=0).max() < 8.0, np.median(tip_err, axis=0)  # measured 5.7
    assert set(t.extra) >= {"sd_x_mm", "sd_y_mm", "sd_z_mm"}
    det = t.status == "detected"
    err = np.linalg.norm(t.corners_px[det] - truth.corners_px[det], axis=2)
    # At 640x360 a band is ~5 px wide and JPEG's half-resolution chroma blurs its ends; the
    # sub-pixel figures are the benchmark's, at 1920x1080.
    assert np.median(err) < 2.0
    np.testing.assert_allclose(t.uv_px[det], t.corners_px[det].mean(axis=1), atol=1e-3)
    cap = cv2.VideoCapture(str(ov))
    assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == FRAMES


def test_image_folder_with_bad_frames_goes_on(session, tmp_path, capsys):
    folder = tmp_path / "frames"
    folder.mkdir()
    cap = cv2.VideoCapture(str(session / "video.avi"))
    for i in range(6):
        ok, img = cap.read()
        assert ok
        cv2.imwrite(str(folder / f"f{i:03d}.png"), img)
    (folder / "f002.png").write_bytes(b"not an image")  # corrupt
    cv2.imwrite(str(folder / "f004.png"), np.zeros((100, 100, 3), np.uint8))  # wrong size
    traj = tmp_path / "traj.csv"
    assert main(["track", str(folder), "--rig", str(session / "rig.toml"), "--out", str(traj)]) == 0
    err = capsys.readouterr().err
    assert "f002.png: cannot decode the image" in err
    assert "frame 4 is 100x100 but the rig's camera is 640x360" in err
    t = read_trajectory(traj)
    assert sorted(set(t.frame.tolist())) == [0, 1, 3, 5]  # every good frame kept


def test_missing_video_is_a_clear_error(session, tmp_path, capsys):
    code = main(
        [
            "track",
            str(tmp_path / "nope.avi"),
            "--rig",
            str(session / "rig.toml"),
            "--out",
            str(tmp_path / "t.csv"),
        ]
    )
    assert code == 1
    assert "no such file" in capsys.readouterr().err


def test_colors_that_find_nothing_are_reported(session, tmp_path, capsys):
    from dataclasses import replace

    rig = load_rig(session / "rig.toml")
    yellow = ((20, 80, 80), (35, 255, 255))
    ins = tuple(
        replace(i, marker=replace(i.marker, hsv_low=yellow[0], hsv_high=yellow[1], color=None))
        for i in rig.instruments
    )
    bad = tmp_path / "rig.toml"
    save_rig(replace(rig, instruments=ins), bad)
    # Tracks past the start-up check (25 frames): repeat the clip's frames in a folder.
    folder = tmp_path / "frames"
    folder.mkdir()
    cap = cv2.VideoCapture(str(session / "video.avi"))
    img = cap.read()[1]
    for i in range(26):
        cv2.imwrite(str(folder / f"f{i:03d}.jpg"), img)
    assert main(["track", str(folder), "--rig", str(bad), "--out", str(tmp_path / "t.csv")]) == 0
    err = capsys.readouterr().err
    assert "found nothing in the first 25 frames" in err and "'left'" in err


def test_band_geometry_impossible_for_the_rig_is_an_error(session, tmp_path, capsys):
    """A rig whose bands are 4 times thicker than the video's: no band of that size about its
    trocar can look like the video's bands, so nothing is taken for them (docs/tracking.md,
    "Things of the band's colour that are not the band"); the run says what the bands' widths
    imply and fails, with every frame written."""
    from dataclasses import replace

    rig = load_rig(session / "rig.toml")
    ins = tuple(
        replace(i, marker=replace(i.marker, diameter_mm=4 * i.marker.diameter_mm))
        for i in rig.instruments
    )
    bad = tmp_path / "rig.toml"
    save_rig(replace(rig, instruments=ins), bad)
    out = tmp_path / "t.csv"
    assert main(["track", str(session / "video.avi"), "--rig", str(bad), "--out", str(out)]) == 1
    err = " ".join(capsys.readouterr().err.split())
    assert "marker.diameter_mm" in err
    for ins in rig.instruments:  # the widths imply the rendered 5 mm band, not the rig's 20 mm
        found = re.search(
            f"{ins.name!r}'s band was not found: .*? as wide as a ([0-9.]+) mm band, where the "
            "rig has 20 mm",
            err,
        )
        assert found and 4.5 < float(found.group(1)) < 6.0, err
    t = read_trajectory(out)
    assert len(t) == 2 * FRAMES
    assert not (t.status == "detected").any()


def test_demo_renders_tracks_and_compares(tmp_path, capsys):
    out = tmp_path / "demo"
    assert (
        main(
            ["demo", "--offline", "--resolution", "640x360", "--seconds", "0.6", "--out", str(out)]
        )
        == 0
    )
    text = capsys.readouterr().out
    for name in (
        "video.avi",
        "rig.toml",
        "truth.csv",
        "robot.csv",
        "preview.png",
        "traj.csv",
        "overlay.mp4",
    ):
        assert (out / name).stat().st_size > 0, name
    assert "against the truth:" in text and "% of visible band-frames detected" in text
    t = read_trajectory(out / "traj.csv")
    assert len(t) == 2 * 15


def test_truncated_video_keeps_every_frame_before_the_cut(session, tmp_path, capsys):
    data = (session / "video.avi").read_bytes()
    cut = tmp_path / "cut.avi"
    cut.write_bytes(data[: len(data) // 2])  # a recording that stopped mid-file
    traj = tmp_path / "traj.csv"
    assert main(["track", str(cut), "--rig", str(session / "rig.toml"), "--out", str(traj)]) == 0
    err = capsys.readouterr().err
    assert "the video ends at frame" in err and "truncated" in err
    t = read_trajectory(traj)
    frames = sorted(set(t.frame.tolist()))
    assert 0 < len(frames) < FRAMES and frames == list(range(len(frames)))


def test_rig_without_pose_and_no_pad_in_view_is_a_clear_error(session, tmp_path, capsys):
    """A rig without a camera pose gets it from the pad in the first frame; a first frame that
    shows no pad stops the run with one line saying what to check."""
    from dataclasses import replace

    rig = load_rig(session / "rig.toml")
    no_pose = tmp_path / "rig.toml"
    save_rig(replace(rig, camera=replace(rig.camera, rvec=None, tvec=None)), no_pose)
    folder = tmp_path / "dark"
    folder.mkdir()
    for i in range(3):
        cv2.imwrite(str(folder / f"f{i}.png"), np.zeros((360, 640, 3), np.uint8))
    code = main(["track", str(folder), "--rig", str(no_pose), "--out", str(tmp_path / "t.csv")])
    assert code == 1
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert "pad" in err and "not found" in err, err


def test_rig_without_pose_gets_it_from_the_pad(session, tmp_path):
    from dataclasses import replace

    rig = load_rig(session / "rig.toml")
    no_pose = tmp_path / "rig.toml"
    save_rig(replace(rig, camera=replace(rig.camera, rvec=None, tvec=None)), no_pose)
    out = tmp_path / "t.csv"
    assert (
        main(["track", str(session / "video.avi"), "--rig", str(no_pose), "--out", str(out)]) == 0
    )
    t = read_trajectory(out)
    truth = read_truth(session / "truth.csv")
    assert np.median(np.abs(t.xyz_mm - truth.tip_mm), axis=0).max() < 8.0


def test_track_fsync_sends_the_trajectory_to_the_disk(session, tmp_path, monkeypatch):
    """``track --fsync``: the trajectory's flushes go to the disk (the first pass's and the
    second's), and the rows are the ones a run without it writes."""
    import os

    synced: list[str] = []
    real = os.fsync

    def counted(fd: int) -> None:
        synced.append(os.readlink(f"/proc/self/fd/{fd}"))
        real(fd)

    monkeypatch.setattr(os, "fsync", counted)
    args = ["track", str(session / "video.avi"), "--rig", str(session / "rig.toml"), "--out"]
    assert main([*args, str(tmp_path / "plain.csv")]) == 0
    assert synced == []
    assert main([*args, str(tmp_path / "synced.csv"), "--fsync"]) == 0
    assert any(p.endswith("synced.csv") for p in synced)
    assert any(p.endswith("synced.csv.partial") for p in synced)  # the offline pass's file
    plain, synced_rows = (
        read_trajectory(tmp_path / "plain.csv"),
        read_trajectory(tmp_path / "synced.csv"),
    )
    assert len(plain) == len(synced_rows) == 2 * FRAMES
    np.testing.assert_array_equal(plain.xyz_mm, synced_rows.xyz_mm)


def _rig_at(rig, width: int, height: int):
    """``rig`` with its camera scaled to ``width`` x ``height`` (a rig made for another
    resolution of the same lens)."""
    from dataclasses import replace

    cam = rig.camera
    s = width / cam.width
    K = ((cam.K[0][0] * s, 0.0, cam.K[0][2] * s), (0.0, cam.K[1][1] * s, cam.K[1][2] * s))
    return replace(rig, camera=replace(cam, width=width, height=height, K=(*K, (0.0, 0.0, 1.0))))


@pytest.mark.parametrize("kind", ["video", "image-folder"])
def test_a_source_of_another_size_than_the_rig_stops_at_once_and_keeps_the_old_output(
    session, tmp_path, capsys, kind
):
    """A 640x360 recording with a rig for 320x180: one line naming both sizes and what to do,
    exit code 2, and nothing written (an earlier trajectory at --out stays as it was)."""
    source = session / "video.avi"
    if kind == "image-folder":
        source = tmp_path / "frames"
        source.mkdir()
        cap = cv2.VideoCapture(str(session / "video.avi"))
        for i in range(3):
            ok, img = cap.read()
            assert ok
            cv2.imwrite(str(source / f"f{i:03d}.png"), img)
    rig = tmp_path / "rig.toml"
    save_rig(_rig_at(load_rig(session / "rig.toml"), 320, 180), rig)
    out = tmp_path / "traj.csv"
    out.write_text("an earlier run's trajectory\n")
    code = main(["track", str(source), "--rig", str(rig), "--out", str(out)])
    lines = [x for x in capsys.readouterr().err.splitlines() if x.strip()]
    assert code == 2
    assert lines == [
        f"error: {source}: frame 0 is 640x360 but the rig's camera ({rig}) is 320x180; nothing "
        "was tracked: give the rig made for this camera at 640x360 (lapsight calibrate camera "
        "writes one), or record at 320x180"
    ]
    assert out.read_text() == "an earlier run's trajectory\n"
    assert not (tmp_path / "traj.bands.json").exists()
