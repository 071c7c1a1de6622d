"""The command line as a user meets it: synth writes its four files, help explains, bad rigs
get one line and exit code 2."""

from __future__ import annotations

import os
import subprocess
import sys

import cv2
import numpy as np
import pytest

from lapsight.cli import main
from lapsight.formats import read_robot, read_truth
from lapsight.rig import load_rig
from lapsight.synthetic.scene import default_rig
from tests.conftest import synth_static

ROBOT_HZ = 125.0


@pytest.fixture(scope="module")
def static_session(tmp_path_factory):
    out = tmp_path_factory.mktemp("static")
    synth_static(out, "320x240", 0.4, "--jpeg-quality", "90", "--seed", "2")
    return out


def test_synth_writes_the_four_files(static_session):
    for name in ("video.avi", "rig.toml", "truth.csv", "robot.csv", "preview.png"):
        assert (static_session / name).stat().st_size > 0, name


def test_synth_video_matches_the_truth(static_session):
    truth = read_truth(static_session / "truth.csv")
    cap = cv2.VideoCapture(str(static_session / "video.avi"))
    frames = []
    while True:
        ok, f = cap.read()
        if not ok:
            break
        frames.append(f)
    assert len(frames) == 10  # 0.4 s at 25 fps
    assert frames[0].shape == (240, 320, 3)
    assert cap.get(cv2.CAP_PROP_FPS) == pytest.approx(25.0)
    assert len(truth) == 2 * len(frames)
    np.testing.assert_allclose(np.unique(truth.time_s), np.arange(10) / 25.0, atol=1e-6)
    assert list(truth.instruments) == ["left", "right"]


def test_synth_robot_log_is_125_hz(static_session):
    robot = read_robot(static_session / "robot.csv")
    left = robot.for_instrument("left")
    dt = np.diff(left.time_s)
    np.testing.assert_allclose(dt, 1 / ROBOT_HZ, atol=1e-6)
    assert len(left) == 50  # 0.4 s


def test_synth_rig_is_the_rendered_camera(static_session):
    rig = load_rig(static_session / "rig.toml")
    ref = default_rig(320, 240)
    assert rig.camera == ref.camera
    assert [i.trocar_mm for i in rig.instruments] == [i.trocar_mm for i in ref.instruments]


def test_jpeg_quality_sets_the_compression(tmp_path):
    sizes = {}
    for q in (20, 95):
        out = tmp_path / f"q{q}"
        synth_static(out, "320x240", 0.2, "--jpeg-quality", str(q), "--no-preview")
        sizes[q] = (out / "video.avi").stat().st_size
        assert not (out / "preview.png").exists()
    assert sizes[20] < 0.6 * sizes[95]


def test_synth_help_explains_every_option(capsys):
    assert main(["synth", "--help"]) == 0
    text = capsys.readouterr().out
    for opt in (
        "--scenario",
        "--resolution",
        "--fps",
        "--jpeg-quality",
        "--seed",
        "--seconds",
        "--motion-blur",
        "--preview",
        "--out",
        "box-edges",
        "suturing",
        "static",
    ):
        assert opt in text, opt


@pytest.mark.parametrize(
    "args, message",
    [
        (["synth", "--resolution", "big", "--out", "x"], "expected WIDTHxHEIGHT"),
        (["synth", "--jpeg-quality", "0", "--out", "x"], "--jpeg-quality"),
        (["synth", "--scenario", "knot", "--out", "x"], "--scenario"),
    ],
)
def test_bad_options_say_what_is_expected(capsys, args, message):
    assert main(args) == 2
    assert message in capsys.readouterr().err


def test_malformed_rig_is_one_line_and_exit_code_2(tmp_path):
    bad = tmp_path / "rig.toml"
    bad.write_text('[camera]\nmodel = "fisheye"\nwidth = -3\n')
    env = dict(os.environ, COLUMNS="200")
    proc = subprocess.run(
        [sys.executable, "-m", "lapsight.cli", "rig", "check", str(bad)],
        capture_output=True,
        text=True,
        env=env,
        timeout=60,
    )
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1
    assert "camera.width" in lines[0] and str(bad) in lines[0]


def test_rig_check_summarises_a_good_rig(static_session, capsys):
    assert main(["rig", "check", str(static_session / "rig.toml")]) == 0
    out = capsys.readouterr().out
    assert "fisheye 320x240" in out and "blue" in out and "green" in out


def test_unwritable_output_is_reported(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    assert (
        main(
            [
                "synth",
                "--scenario",
                "static",
                "--resolution",
                "320x240",
                "--seconds",
                "0.1",
                "--out",
                str(blocker / "sub"),
            ]
        )
        == 1
    )
    assert "cannot create the output folder" in capsys.readouterr().err


# ------------------------------------------------------------------ markup in user text -------
# Rich markup in names, keys and paths is text (issue 13, item 3): "[/x]" raised MarkupError
# (a traceback, exit 1) and "[bold]" vanished from what was printed.
MARKUP = "[/x] [bold]Z"


@pytest.fixture
def markup_rig(static_session, tmp_path, monkeypatch):
    """Short relative paths holding markup (the folders ``[bold]v`` and ``[/x]y``: ``x]y`` in
    ``[``), the video and a rig whose instruments are named MARKUP and ``[red]R``; the terminal
    400 wide."""
    import dataclasses
    import shutil

    from lapsight.rig import save_rig

    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("COLUMNS", "400")
    for folder in ("[bold]v", "[/x]y"):
        os.makedirs(folder)
    shutil.copy(static_session / "video.avi", "[bold]v/video.avi")
    rig = load_rig(static_session / "rig.toml")
    left, right = rig.instruments
    named = (dataclasses.replace(left, name=MARKUP), dataclasses.replace(right, name="[red]R"))
    save_rig(dataclasses.replace(rig, instruments=named), "[/x]y/rig.toml")
    return "[/x]y/rig.toml"


def test_rig_check_prints_markup_in_paths_and_names_as_text(markup_rig, capsys):
    import shutil

    shutil.copy(markup_rig, "[bold]v/rig.toml")
    for path in (markup_rig, "[bold]v/rig.toml"):
        assert main(["rig", "check", path]) == 0
        out = capsys.readouterr().out
        assert out.startswith(f"{path}: ok\n"), out
        assert f"  {MARKUP} trocar " in out and f"  {'[red]R':7s} trocar " in out, out


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (
            lambda t: t.replace("[pad]", '[pad]\n"[/x] [bold]k" = 1'),
            'pad."[/x] [bold]k" is not a known key (known keys: width_mm, depth_mm, hsv_low, '
            "hsv_high)",
        ),
        (
            lambda t: t.replace('model = "fisheye"', 'model = "[/x] [bold]v"'),
            'camera.model must be "fisheye" or "pinhole", got \'[/x] [bold]v\'',
        ),
    ],
    ids=["key", "value"],
)
@pytest.mark.parametrize("command", ["rig-check", "track", "assess", "live"])
def test_a_malformed_rig_key_or_value_with_markup_is_one_line_of_text(
    markup_rig, capsys, edit, message, command
):
    bad = "[/x]y/bad.toml"
    with open(markup_rig) as f:
        text = f.read()
    with open(bad, "w") as f:
        f.write(edit(text))
    args = {
        "rig-check": ["rig", "check", bad],
        "track": ["track", "[bold]v/video.avi", "--rig", bad, "--out", "[/x]y/t.csv"],
        "assess": ["assess", "[/x]y/none.csv", "--rig", bad, "--no-save"],
        "live": ["live", "--source", "[bold]v/video.avi", "--rig", bad, "--sessions", "[/x]y/s"],
    }[command]
    if command == "assess":  # a trajectory to assess, so that the rig is the one thing wrong
        from lapsight.formats import TrajectoryWriter

        with TrajectoryWriter("[/x]y/none.csv") as w:
            for i in range(5):
                for name in (MARKUP, "[red]R"):
                    w.write(i, i / 25, name, "detected", [i, 0, 10], [100, 100])
    code = main(args)
    err = capsys.readouterr().err
    lines = [x for x in err.splitlines() if x.strip()]
    assert code == 2 and lines == [f"error: {bad}: {message}"], err


def test_track_assess_and_history_print_markup_in_paths_and_names_as_text(markup_rig, capsys):
    traj, report, db = "[/x]y/t.csv", "[/x]y/report.html", "[bold]v/db.sqlite"
    assert main(["track", "[bold]v/video.avi", "--rig", markup_rig, "--out", traj]) == 0
    out = capsys.readouterr().out
    assert f"  trajectory {traj}\n" in out, out
    rows = [x for x in out.splitlines() if x.startswith("│")]
    assert any(x.startswith(f"│ {MARKUP} ") for x in rows), out
    assert any(x.startswith("│ [red]R ") for x in rows), out
    assert read_trajectory_names(traj) == {MARKUP, "[red]R"}

    args = ["assess", traj, "--rig", markup_rig, "--trainee", MARKUP, "--db", db, "--out", report]
    assert main(args) == 0
    out = capsys.readouterr().out
    assert f"report: {report}\n" in out and "stored as session 1\n" in out, out
    assert f"\n{MARKUP}" in out and "\n[red]R" in out, out  # the metrics table's owner rows

    assert main(["history", "--trainee", MARKUP, "--db", db]) == 0
    out = capsys.readouterr().out
    assert out.lstrip().startswith(f"{MARKUP}: free"), out
    assert main(["history", "--trainee", "[/x] nobody", "--db", db]) == 0
    assert capsys.readouterr().out == f"no sessions of '[/x] nobody' in {db}\n"


def read_trajectory_names(path: str) -> set[str]:
    from lapsight.formats import read_trajectory

    return {str(n) for n in read_trajectory(path).instrument}


@pytest.mark.parametrize(
    ("content", "message"),
    [
        (
            lambda text: text + "#" * (1 << 20),
            "the rig file is {size} bytes, over the limit of 1048576 (1 MB); a rig file is a few "
            "kilobytes: is this the right file?",
        ),
        (
            lambda text: text.replace("width = 320", "width = 100000000000000000000"),
            "camera.width must be from 1 to 16384 pixels, got 100000000000000000000",
        ),
    ],
    ids=["over-1-MB", "width-1e20"],
)
def test_rig_check_refuses_a_huge_file_or_value_with_one_line(
    static_session, tmp_path, capsys, content, message
):
    bad = tmp_path / "rig.toml"
    bad.write_text(content((static_session / "rig.toml").read_text()))
    assert main(["rig", "check", str(bad)]) == 2
    captured = capsys.readouterr()
    assert captured.out == ""
    size = bad.stat().st_size
    assert captured.err.splitlines() == [f"error: {bad}: {message.format(size=size)}"]
