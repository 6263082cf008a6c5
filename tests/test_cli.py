"""The command line, driven as a user would (in-process through ``main``)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from groundstation.cli import main
from groundstation.log.mcap_log import read_flight_log


def test_simulate_writes_a_summary_a_log_and_plots(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    log = tmp_path / "run.mcap"
    plots = tmp_path / "plots"
    code = main(
        ["simulate", "paper", "--controller", "centralized", "--steps", "6", "--log", str(log),
         "--plots", str(plots)]
    )  # fmt: skip
    assert code == 0
    out = capsys.readouterr().out
    assert "min separation [m]" in out and "separation violations" in out
    flight = read_flight_log(log)
    assert flight.position_m.shape == (6, 10, 2)
    assert flight.metadata["controller"] == "centralized"
    assert sorted(p.name for p in plots.glob("*.png"))[:2] == [
        "fig1_trajectories.png",
        "fig2_separation.png",
    ]


def test_simulate_dmpc_warns_about_the_papers_contradictions(
    capsys: pytest.CaptureFixture[str],
) -> None:
    assert main(["simulate", "paper", "--steps", "2"]) == 0
    captured = capsys.readouterr()
    err = captured.err
    assert "Lemma 1" in err and "η1" in err
    # With the safety filter (the default) the run is held to r_n itself, not r_n − α.
    row = next(line for line in captured.out.splitlines() if "min separation [m]" in line)
    assert ">= 5.000" in row
    assert main(["simulate", "paper", "--steps", "2", "--no-safety-filter"]) == 0
    row = next(line for line in capsys.readouterr().out.splitlines() if "min separation" in line)
    assert ">= 4.499" in row  # the paper's controller alone: r_n − α, α = 0.5006 m at ε = 0.5
    assert "Assumption 2" in err


def test_simulate_rho_override_reaches_the_controller_and_the_log(tmp_path: Path) -> None:
    log = tmp_path / "rho.mcap"
    assert main(["simulate", "paper", "--steps", "2", "--rho", "100", "--log", str(log)]) == 0
    assert json.loads(read_flight_log(log).metadata["admm_params"])["rho"] == 100.0


def test_bad_rho_override_is_refused_naming_the_argument(
    capsys: pytest.CaptureFixture[str],
) -> None:
    assert main(["simulate", "paper", "--steps", "2", "--rho", "-1"]) == 2
    err = capsys.readouterr().err
    assert "<arguments>" in err and "admm.rho" in err


def test_bad_scenario_is_refused_naming_file_and_key(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text('[scenario]\nname = "x"\nsteps = 5\n[flock]\nr_sep_m = 5.0\nr_comm_m = 4.0\n')
    assert main(["simulate", str(bad)]) == 2
    err = capsys.readouterr().err
    assert str(bad) in err and "flock.r_comm_m" in err


def test_unknown_key_is_refused(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "typo.toml"
    bad.write_text('[scenario]\nname = "x"\nsteps = 5\n[admm]\nrhoo = 3.0\n')
    assert main(["simulate", str(bad)]) == 2
    assert "admm.rhoo" in capsys.readouterr().err


def test_montecarlo_writes_summaries_and_figures(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "mc"
    code = main(
        ["montecarlo", "--runs", "2", "--steps", "5", "--controllers", "centralized",
         "olfati-saber", "--rho", "250", "--out", str(out)]
    )  # fmt: skip
    assert code == 0
    doc = json.loads((out / "montecarlo.json").read_text())
    assert doc["scenario"]["name"] == "paper"
    assert doc["scenario"]["admm"]["rho"] == 250.0
    assert {r["label"] for r in doc["runs"]} == {"Centralized MPC", "Olfati-Saber"}
    assert len(doc["runs"]) == 4
    assert len(doc["t_s"]) == 5
    rows = (out / "montecarlo.csv").read_text().splitlines()
    assert len(rows) == 5  # header + 4 runs
    for name in ("fig6_tracking_error.png", "fig7_deviation_energy.png", "fig8_edges.png"):
        assert (out / name).stat().st_size > 0
    assert "Monte Carlo" in capsys.readouterr().out


def test_plot_turns_a_log_into_figures(tmp_path: Path) -> None:
    log = tmp_path / "os.mcap"
    assert main(["simulate", "experiment", "--controller", "olfati-saber", "--steps", "8",
                 "--log", str(log)]) == 0  # fmt: skip
    out = tmp_path / "figs"
    assert main(["plot", str(log), "--out", str(out), "--experiment"]) == 0
    names = {p.name for p in out.glob("*.png")}
    assert "fig1_trajectories.png" in names
    assert any(n.startswith("fig11") for n in names)


def test_plot_refuses_a_file_that_is_no_flight_log(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"not an mcap file")
    assert main(["plot", str(junk)]) == 2
    assert "junk.mcap" in capsys.readouterr().err


def test_scenarios_lists_the_builtins(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["scenarios"]) == 0
    out = capsys.readouterr().out
    for name in ("paper", "paper-3d", "experiment"):
        assert name in out


def test_the_flight_table_shows_each_vehicles_late_steps_on_its_plan() -> None:
    from rich.console import Console

    from groundstation.cli import flight_table
    from groundstation.runtime.station import FlightSummary, VehicleSummary

    vehicles = tuple(
        VehicleSummary(vid, "landed", True, True, False, "NONE", 600, 0.08, late)
        for vid, late in (("v1", 0), ("v2", 7))
    )
    summary = FlightSummary(
        "sitl-2", True, "", 30.0, 20.0, 200, 0, (0.2, 1.0, 2.0), (20.0, 40.0, 50.0),
        (30.0, 60.0, 70.0), 1.5, 1.4, 0, float("inf"), vehicles, (), "", None,
    )  # fmt: skip
    console = Console(record=True, width=200)
    console.print(flight_table(summary))
    text = console.export_text()
    assert "late steps" in text
    rows = {line.split()[1]: line.split() for line in text.splitlines() if "landed" in line}
    assert rows["v1"][-2] == "0" and rows["v2"][-2] == "7"  # the last column, before │


@pytest.mark.parametrize(
    ("completed", "reason", "problems", "code", "title"),
    [
        (True, "", (), 0, "flight sitl-2: completed"),
        (False, "stop requested", (), 1, "flight sitl-2: ended early (stop requested)"),
        (
            True,
            "",
            ("v2 never flew the flock: in AUTO.LOITER, not in the mode that obeys setpoints",),
            3,
            "flight sitl-2: completed with 1 problem: v2 never flew the flock: in AUTO.LOITER",
        ),
    ],
)
def test_a_flight_whose_vehicles_did_not_obey_is_not_completed(
    completed: bool, reason: str, problems: tuple[str, ...], code: int, title: str
) -> None:
    from rich.console import Console

    from groundstation.cli import flight_exit_code, flight_table
    from groundstation.runtime.station import FlightSummary

    summary = FlightSummary(
        "sitl-2", completed, reason, 30.0, 20.0, 200, 0, (0.2, 1.0, 2.0), (20.0, 40.0, 50.0),
        (30.0, 60.0, 70.0), 1.5, 1.4, 0, float("inf"), (), (), "", None, problems=problems,
    )  # fmt: skip
    assert summary.clean is (completed and not problems)
    assert flight_exit_code(summary) == code
    console = Console(record=True, width=300)
    console.print(flight_table(summary))
    assert title in " ".join(console.export_text().split())


def test_sitl_takes_the_simulators_options_as_the_readme_shows() -> None:
    import subprocess
    import sys

    from groundstation.runtime.sitl import free_udp_ports

    base = free_udp_ports(2)
    cmd = [sys.executable, "-m", "groundstation", "sitl", "--vehicles", "2", "--base-port"]
    proc = subprocess.Popen([*cmd, str(base)], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None
        lines = [proc.stdout.readline().strip() for _ in range(3)]  # bounded: three lines
    finally:
        proc.kill()
        proc.wait(10.0)
    assert lines == [
        f"vehicle 1 udp:127.0.0.1:{base}",
        f"vehicle 2 udp:127.0.0.1:{base + 1}",
        "ready",
    ]
    helped = subprocess.run(
        [sys.executable, "-m", "groundstation", "sitl", "--help"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert helped.returncode == 0 and "--vehicles" in helped.stdout
    assert helped.stdout.startswith("usage: groundstation sitl")  # its own verb, documented
    for option in ("--base-port", "--autopilot", "--param", "--origin", "--signing-key"):
        assert option in helped.stdout


def test_a_flight_without_control_cycles_shows_no_nan_or_inf() -> None:
    from rich.console import Console

    from groundstation.cli import flight_table
    from groundstation.runtime.station import FlightSummary

    nothing = (float("nan"),) * 3  # what the station reports for a list with no samples
    summary = FlightSummary(
        "sitl-2", False, "not ready after 30 s", 31.0, 0.0, 0, 0, nothing, nothing, nothing,
        float("inf"), 1.4, 0, float("inf"), (), (), "", None,
    )  # fmt: skip
    console = Console(record=True, width=400)
    console.print(flight_table(summary))
    text = " ".join(console.export_text().split()).lower()
    assert "nan" not in text and "inf" not in text.replace("interlock", "")
    assert "0 cycles" in text and "dmpc step: none" in text
    assert "no two vehicles flew together (floor 1.40)" in text


def test_check_validates_a_mission_without_flying_it(
    capsys: pytest.CaptureFixture[str],
) -> None:
    assert main(["check", "examples/px4-3.toml"]) == 0
    out = capsys.readouterr().out
    assert "mission px4-3: valid" in out and "nothing was connected or flown" in out
    assert "2.900 m" in out  # r_n − α = 3.0 − 0.1
    assert "MPC_XY_VEL_I_ACC in [1.6, 2.4]" in out  # what pre-arm will require
    assert "connect → prearm → arm → takeoff 3 m → flock 30 s" in " ".join(out.split())


def test_check_refuses_a_bad_mission_naming_the_file_and_the_key(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = tmp_path / "bad.toml"
    text = (Path(__file__).resolve().parents[1] / "examples" / "sitl-4.toml").read_text()
    path.write_text(text.replace("max_speed_mps = 0.9", "max_speed_mps = -0.9", 1))
    assert "max_speed_mps = -0.9" in path.read_text()
    assert main(["check", str(path)]) == 2
    captured = capsys.readouterr()
    assert str(path) in captured.err and "flock.max_speed_mps" in captured.err
    assert "Traceback" not in captured.err + captured.out
