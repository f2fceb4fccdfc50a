"""`vehjax frf` and `vehjax simulate`: JSON, CSV round trips, noise, plots, bad input."""

import json
from pathlib import Path

import numpy as np
import pytest

import vehjax
from vehjax import frf
from vehjax.cli import main, parse_freqs
from vehjax.data import read_csv


def test_parse_freqs_includes_stop():
    np.testing.assert_allclose(parse_freqs("0.5:30:0.1")[[0, -1]], [0.5, 30.0])
    assert len(parse_freqs("0.5:30:0.1")) == 296 and len(parse_freqs("1:2:0.3")) == 4
    for bad in ("1:2", "a:b:c", "2:1:0.1", "1:2:0", "-1:2:1"):
        with pytest.raises(ValueError, match="--freqs"):
            parse_freqs(bad)


def test_frf_json_matches_library(capsys):
    assert main(["frf", "truck48", "--from", "road.FL", "--to", "driver_seat.az", "--freqs", "1:3:0.5", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["f_hz"] == [1.0, 1.5, 2.0, 2.5, 3.0]
    H = frf.frf(vehjax.load_model("truck48"), ["road.FL"], ["driver_seat.az"], out["f_hz"])[:, 0, 0]
    np.testing.assert_allclose(np.array(out["re"]) + 1j * np.array(out["im"]), H, rtol=1e-12)


def test_frf_errors(capsys):
    assert main(["frf", "truck48", "--from", "road.XX", "--to", "driver_seat.az"]) == 2
    assert "unknown FRF input 'road.XX'" in capsys.readouterr().err
    assert main(["frf", "truck48", "--from", "road.FL", "--to", "driver_seat.az", "--freqs", "0:1:0.5"]) == 2
    err = capsys.readouterr().err
    assert "singular at 0 Hz" in err and err.count("\n") == 1


def test_simulate_csv_round_trip_and_noise(tmp_path, capsys):
    out = tmp_path / "run.csv"
    assert (
        main(["simulate", "cabframe12", "--road", "C", "--duration", "3", "--out", str(out)]) == 2
    )  # no road channels
    assert "no road channels" in capsys.readouterr().err
    assert (
        main(
            [
                "simulate",
                "truck48",
                "--road",
                "C",
                "--duration",
                "4",
                "--seed",
                "2",
                "--out",
                str(out),
                "--outputs",
                "driver_seat.az,cab.z,cab_FL.strokez",
            ]
        )
        == 0
    )
    text = capsys.readouterr().out
    assert "driver_seat.az" in text and "uncomfortable" in text  # every ISO label ends so
    cols, values = read_csv(out)
    assert cols == ["t", "road.FL", "road.FR", "road.RL", "road.RR", "driver_seat.az", "cab.z", "cab_FL.strokez"]
    assert values.shape == (401, 8) and np.allclose(np.diff(values[:, 0]), 0.01)
    # the written road replayed through --input gives the same response
    inp = tmp_path / "input.csv"
    inp.write_text("\n".join([",".join(cols[:5])] + [",".join(f"{x:.10g}" for x in row[:5]) for row in values]))
    out2 = tmp_path / "replay.csv"
    assert (
        main(
            [
                "simulate",
                "truck48",
                "--input",
                str(inp),
                "--out",
                str(out2),
                "--outputs",
                "driver_seat.az,cab.z,cab_FL.strokez",
            ]
        )
        == 0
    )
    np.testing.assert_allclose(read_csv(out2)[1][:, 5:], values[:, 5:], rtol=1e-6, atol=1e-9)
    # noise at 20 dB: the noise r.m.s. is a tenth of each channel's r.m.s.
    out3 = tmp_path / "noisy.csv"
    assert (
        main(
            [
                "simulate",
                "truck48",
                "--input",
                str(inp),
                "--out",
                str(out3),
                "--outputs",
                "driver_seat.az",
                "--noise",
                "20",
            ]
        )
        == 0
    )
    noisy = read_csv(out3)[1][:, 5]
    clean = values[:, 5]
    ratio = np.sqrt(np.mean((noisy - clean) ** 2)) / np.sqrt(np.mean(clean**2))
    assert 0.08 < ratio < 0.12


def test_simulate_controllers_change_the_ride(capsys):
    rms = {}
    for ctrl in ("passive", "skyhook", "lqg"):
        assert (
            main(
                [
                    "simulate",
                    "truck48",
                    "--road",
                    "C",
                    "--duration",
                    "8",
                    "--controller",
                    ctrl,
                    "--outputs",
                    "driver_seat.az",
                ]
            )
            == 0
        )
        line = [l for l in capsys.readouterr().out.splitlines() if l.startswith("driver_seat.az")][0]
        rms[ctrl] = float(line.split()[1])
    assert rms["skyhook"] != rms["passive"]
    assert rms["lqg"] < 0.9 * min(rms["skyhook"], rms["passive"])  # the model-based design, for the seat


def test_simulate_lqg_needs_a_seat(tmp_path, capsys):
    """``--controller lqg`` minimises the driver seat's acceleration: a model without that point is
    a one-line error naming it, exit status 2."""
    text = (
        (Path(vehjax.__file__).parent / "presets" / "truck48.toml")
        .read_text()
        .replace('"driver_seat"', '"passenger_seat"')
    )
    assert '"passenger_seat"' in text
    path = tmp_path / "noseat.toml"
    path.write_text(text)
    assert main(["simulate", str(path), "--road", "C", "--duration", "1", "--controller", "lqg"]) == 2
    err = capsys.readouterr().err.strip()
    assert "'driver_seat'" in err and "\n" not in err


@pytest.mark.parametrize(
    "content, message",
    [
        ("t,road.FL,road.FR,road.RL\n0,0,0,0\n0.01,0,0,0\n", "missing column 'road.RR'"),
        ("t,road.FL,road.FR,road.RL,road.RR,extra\n0,0,0,0,0,0\n0.01,0,0,0,0,0\n", "unknown column 'extra'"),
        ("road.FL,road.FR,road.RL,road.RR\n0,0,0,0\n", "missing column 't'"),
        ("t,road.FL,road.FR,road.RL,road.RR\n0,0,0,0,0\n0.01,0,nan,0,0\n", "column 'road.FR', row 3: not finite"),
        ("t,road.FL,road.FR,road.RL,road.RR\n0,0,0,0,0\n0.01,0,x,0,0\n", "column 'road.FR', row 3: not a number"),
        ("t,road.FL,road.FR,road.RL,road.RR\n0,0,0,0,0\n0.01,0,0,0,0\n0.03,0,0,0,0\n", "row 4: non-uniform time step"),
        ("t,road.FL,road.FR,road.RL,road.RR\n0,0,0,0,0\n0,0,0,0,0\n", "row 3: time does not increase"),
        ("t,road.FL,road.FR,road.RL,road.RR\n0,0.1,0,0,0\n0.01,0,0,0,0\n", "column 'road.FL', row 2: must start at 0"),
        ("t,road.FL,road.FR,road.RL,road.RR\n0,0,0,0,0\n", "need at least 2"),
        ("t,road.FL,road.FR,road.RL,road.RR\n0,0,0,0,0\n0.01,0,0,0\n", "row 3: 4 cells"),
    ],
)
def test_simulate_bad_input_csv(tmp_path, capsys, content, message):
    path = tmp_path / "bad.csv"
    path.write_text(content)
    assert main(["simulate", "truck48", "--input", str(path)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "bad.csv" in err and message in err, err


def test_plots_are_written(tmp_path, capsys):
    pytest.importorskip("matplotlib")
    assert (
        main(["frf", "cab6", "--from", "driver_seat.fz", "--to", "driver_seat.az", "--plot", str(tmp_path / "f.png")])
        == 0
    )
    out = capsys.readouterr()
    assert out.out.startswith("# FRF driver_seat.fz -> driver_seat.az") and f"wrote {tmp_path / 'f.png'}" in out.err
    assert main(["simulate", "truck48", "--road", "B", "--duration", "3", "--plot", str(tmp_path / "s.png")]) == 0
    assert f"wrote {tmp_path / 's.png'}" in capsys.readouterr().err
    for name in ("f.png", "s.png"):
        assert (tmp_path / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.slow
def test_psd_weighted_rms_matches_a_long_simulation(linear_truck48, capsys):
    """`vehjax psd`'s Wk r.m.s. (S_y = H S_u Hᴴ, the isotropic tracks and wheelbase delays) against
    the time-domain r.m.s. of the linear truck over 12 roads of 300 s (3600 s), generated with the
    same track width and sampling: the time-domain estimate's standard error is about 0.5 %.
    (The tyres keep the seat's response below 12.5 Hz, where the 100 Hz discrete Wk filter is
    within 0.5 % of the standard's; vehjax.comfort.)"""
    import jax
    from conftest import seat_weighted_rms

    from vehjax import road

    path = linear_truck48
    width, dt, n, speed = 1.5, 0.01, 30000, 60.0
    args = ["psd", str(path), "--road", "C", "--speed", str(speed), "--to", "driver_seat.az", "--to", "cab.z"]
    assert main([*args, "--track-width", str(width), "--dt", str(dt), "--json"]) == 0
    captured = capsys.readouterr()
    report, seat = json.loads(captured.out), json.loads(captured.out)["channels"][0]
    assert (
        seat["channel"] == "driver_seat.az" and seat["weighting"] == "Wk" and report["channels"][1]["weighting"] is None
    )
    model = vehjax.load_model(path)
    assert not model.topology.bump_stops
    x, y = model.road_channel_positions()
    with jax.enable_x64(True):
        keys = jax.random.split(jax.random.PRNGKey(3), 12)
        options = road.Iso8608Options(track_width=width)
        roads = np.asarray(road.iso8608_channels_batch(keys, "C", speed / 3.6, dt, n, x, y, options=options))
    rms_time = seat_weighted_rms(model, roads, dt)  # after the 5 m fade-in and the start
    assert abs(seat["weighted_rms"] / rms_time - 1) < 0.03, (seat["weighted_rms"], rms_time)
    # the track width is the road's: narrower tracks, more coherent, less roll input, another figure
    assert main([*args, "--dt", str(dt), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["channels"][0]["weighted_rms"] != pytest.approx(seat["weighted_rms"])


def test_psd_table_and_errors(tmp_path, capsys):
    assert main(["psd", "truck48", "--road", "C", "--to", "driver_seat.az", "--to", "cab_FL.strokez"]) == 0
    out = capsys.readouterr()
    lines = out.out.splitlines()
    assert lines[0].startswith("# preset:truck48: ISO 8608 class C, 60 km/h, tracks 1.8 m apart")
    seat, stroke = lines[2].split(), lines[3].split()
    assert seat[0] == "driver_seat.az" and seat[2] == "Wk" and stroke[2:4] == ["-", "-"]
    assert "free-stroke system" in out.err
    for bad, message in (
        (["--to", "driver_seat.qq"], "driver_seat.qq"),
        (["--to", "driver_seat.az", "--road", "Z"], "unknown ISO 8608 road class"),
        (["--to", "driver_seat.az", "--freqs", "0:2:0.5"], "start above 0 Hz"),
        (["--to", "driver_seat.az", "--track-width", "0"], "must be > 0"),
    ):
        assert main(["psd", "truck48", "--road", "C", *bad]) == 2
        err = capsys.readouterr().err
        assert message in err and err.count("\n") == 1, err
    assert main(["psd", "cabframe12", "--road", "C", "--to", "driver_seat.az"]) == 2
    assert "no road channels" in capsys.readouterr().err


def test_simulate_track_width_default_unchanged(capsys):
    """--track-width's default is the road module's 1.8 m: the figures of every earlier run stand."""
    args = ["simulate", "truck48", "--road", "C", "--duration", "3", "--outputs", "driver_seat.az", "--json"]
    runs = []
    for extra in ([], ["--track-width", "1.8"], ["--track-width", "0.6"]):
        assert main([*args, *extra]) == 0
        runs.append(json.loads(capsys.readouterr().out)["comfort"][0]["weighted_rms"])
    assert runs[0] == runs[1] != runs[2]


def test_files_are_written_when_stdout_closes(tmp_path):
    """`vehjax simulate ... --plot run.png --out run.csv --json | head -c 10`: the reader goes away
    before the summary is printed, and the files asked for are written all the same."""
    import subprocess
    import sys

    pytest.importorskip("matplotlib")
    png, csv = tmp_path / "run.png", tmp_path / "run.csv"
    cmd = [sys.executable, "-m", "vehjax", "simulate", "truck48", "--road", "B", "--duration", "2"]
    proc = subprocess.Popen([*cmd, "--plot", str(png), "--out", str(csv), "--json"], stdout=subprocess.PIPE)
    proc.stdout.close()  # before anything is printed
    assert proc.wait(timeout=300) == 141
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and csv.stat().st_size > 0
