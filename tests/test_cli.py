"""The ``softshape`` command line, run in-process through ``cli.main`` (and once as a real subprocess).

Each basis is one compilation of the reconstruction (~15 s on two cores), so the tests share one simulated
3 x 3 dataset and run each basis once.
"""

import contextlib
import io
import json
import math
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from shared_data import SHARED, absent

from softshape_jax import BR2, cli, save_basis
from softshape_jax import basis as make_basis
from softshape_jax.io import load_dataset

FRAME_KEYS = {"id", "coefficients", "tip_pose", "cost", "rms_px", "iterations", "converged", "status",
              "tip_cov_mm2", "backbone_s_mm", "backbone_mm"}
TOP_KEYS = {"format", "basis", "base_pose", "frames"}
SUMMARY = re.compile(r"^(\d+) frames, (\d+) converged, median RMS ([0-9.]+|nan) px, ([0-9.]+) s solving, "
                     r"([0-9.]+) s in all\b")


def _main(argv: list[str]) -> tuple[int, str, str]:
    """``cli.main(argv)`` with its stdout and stderr captured."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = cli.main([str(a) for a in argv])
    return code, out.getvalue(), err.getvalue()


@pytest.fixture(scope="module")
def simulated(tmp_path_factory):
    folder = tmp_path_factory.mktemp("cli") / "sim"
    code, out, err = _main(["simulate", folder, "--grid", "3"])
    assert code == 0, err
    assert out.startswith("wrote 9 frames")
    return folder


@pytest.fixture(scope="module")
def pwc2_run(simulated):
    results = simulated.parent / "R.json"
    code, out, err = _main(["reconstruct", simulated, "--basis", "pwc2", "--out", results])
    return dict(code=code, out=out, err=err, path=results)


def _check_document(document: dict, dataset, basis_name: str, num_coefficients: int) -> None:
    assert set(document) == TOP_KEYS
    assert document["format"] == "softshape-results/1"
    assert document["basis"] == basis_name
    np.testing.assert_allclose(document["base_pose"], dataset.base_pose, atol=1e-12)
    assert [f["id"] for f in document["frames"]] == list(dataset.frame_ids)
    length = dataset.arm.length_mm
    for frame in document["frames"]:
        assert set(frame) == FRAME_KEYS
        assert isinstance(frame["converged"], bool) and isinstance(frame["iterations"], int)
        assert isinstance(frame["status"], str) and frame["converged"] == (frame["status"] == "converged")
        assert len(frame["coefficients"]) == num_coefficients
        tip = np.asarray(frame["tip_pose"])
        assert tip.shape == (4, 4) and np.all(np.isfinite(tip))
        assert math.isfinite(frame["cost"]) and frame["cost"] >= 0
        assert math.isfinite(frame["rms_px"]) and frame["rms_px"] >= 0
        covariance = np.asarray(frame["tip_cov_mm2"])
        assert covariance.shape == (3, 3)
        np.testing.assert_allclose(covariance, covariance.T, atol=1e-12)
        s = np.asarray(frame["backbone_s_mm"])
        backbone = np.asarray(frame["backbone_mm"])
        assert s[0] == 0.0 and math.isclose(s[-1], length) and np.all(np.diff(s) > 0)
        assert backbone.shape == (s.size, 3)
        np.testing.assert_allclose(backbone[0], dataset.base_pose[:3, 3], atol=1e-9)
        np.testing.assert_allclose(backbone[-1], tip[:3, 3], atol=1e-6)


def test_simulate_writes_a_dataset_and_its_truth(simulated):
    dataset = load_dataset(simulated)
    assert dataset.num_frames == 9 and dataset.base_pose is not None
    truth = json.loads((simulated / "truth.json").read_text())
    assert [f["id"] for f in truth["frames"]] == list(dataset.frame_ids)


def test_reconstruct_writes_a_table_with_the_results_file_s_numbers(simulated, pwc2_run, tmp_path):
    import csv

    table = tmp_path / "results.csv"
    code, out, err = _main(["reconstruct", simulated, "--basis", "pwc2", "--format", "csv", "--out", table])
    assert code == 0, err
    rows = list(csv.DictReader(table.open()))
    frames = json.loads(pwc2_run["path"].read_text())["frames"]
    assert [row["frame"] for row in rows] == [frame["id"] for frame in frames]
    for row, frame in zip(rows, frames, strict=True):
        assert row["status"] == frame["status"]
        pose = np.asarray(frame["tip_pose"])
        np.testing.assert_allclose([float(row[f"tip_{a}_mm"]) for a in "xyz"], pose[:3, 3], rtol=1e-12)
        np.testing.assert_allclose([float(row[f"tangent_{a}"]) for a in "xyz"], pose[:3, 0], rtol=1e-12)
        np.testing.assert_allclose([float(row[f"a{i}"]) for i in range(4)], frame["coefficients"], rtol=1e-12)
        largest = np.sqrt(np.linalg.eigvalsh(np.asarray(frame["tip_cov_mm2"]))[-1])
        np.testing.assert_allclose(float(row["tip_sigma_mm"]), largest, rtol=1e-12)


def test_simulate_tubes_writes_masks_and_refuses_the_other_robot_s_options(tmp_path):
    code, out, err = _main(["simulate", tmp_path / "tubes", "--robot", "tubes", "--frames", "2", "--masks",
                            "centreline", "--cameras", "1"])
    assert code == 0, err
    assert out.startswith("wrote 2 frames of centreline masks in 1 camera to")
    dataset = load_dataset(tmp_path / "tubes")
    assert dataset.num_frames == 2 and dataset.camera_spec["model"] == "pinhole" and dataset.pictured.all()
    for argv, flag in ((["--robot", "tubes", "--grid", "3"], "--grid"), (["--frames", "3"], "--frames"),
                       (["--robot", "tubes", "--dropout", "0"], "--dropout")):
        code, out, err = _main(["simulate", tmp_path / "refused", *argv])
        assert code == 2 and err.count("\n") == 1 and f"{flag} is an option of --robot" in err, err
        assert not (tmp_path / "refused").exists()


def test_reconstruct_writes_every_key_of_the_results_format(simulated, pwc2_run):
    assert pwc2_run["code"] == 0, pwc2_run["err"]
    document = json.loads(pwc2_run["path"].read_text())
    _check_document(document, load_dataset(simulated), "pwc2", 4)
    assert sum(f["converged"] for f in document["frames"]) >= 8


def test_write_results_refuses_ids_or_a_basis_that_are_not_the_result_s(simulated, tmp_path):
    from softshape_jax import InputError, reconstruct, write_results

    dataset = load_dataset(simulated)
    result = reconstruct(dataset, "pwc2")
    for ids, name, reason in ((dataset.frame_ids[:3], "pwc2", "3 frame ids for a result of 9 frames"),
                              ((*dataset.frame_ids, "extra"), "pwc2", "10 frame ids"),
                              (dataset.frame_ids, "poly7", "of basis 'pwc2', not 'poly7'")):
        with pytest.raises(InputError, match=reason):
            write_results(result, tmp_path / "R.json", ids, name)
    assert not (tmp_path / "R.json").exists()
    write_results(result, tmp_path / "R.json", dataset.frame_ids)  # (the basis: the result's own)
    document = json.loads((tmp_path / "R.json").read_text())
    assert len(document["frames"]) == 9 and document["basis"] == "pwc2"


def test_reconstruct_prints_a_one_line_summary(pwc2_run):
    document = json.loads(pwc2_run["path"].read_text())
    first = pwc2_run["out"].splitlines()[0]
    match = SUMMARY.match(first)
    assert match, first
    frames, converged, median, solving, in_all = match.groups()
    rms = [f["rms_px"] for f in document["frames"] if f["converged"]]
    assert int(frames) == 9 and int(converged) == len(rms)
    assert math.isclose(float(median), float(np.median(rms)), abs_tol=5e-4)
    assert 0 < float(solving) <= float(in_all)  # the time in all adds loading, imports and writing
    assert str(pwc2_run["path"]) in first


def test_reconstruct_writes_beside_the_dataset_by_default(simulated, pwc2_run, tmp_path):
    folder = tmp_path / "copy"
    shutil.copytree(simulated, folder)
    code, out, err = _main(["reconstruct", folder])  # default basis pwc2: the compile is shared
    assert code == 0, err
    document = json.loads((folder / "results.json").read_text())
    assert document["basis"] == "pwc2" and len(document["frames"]) == 9


@pytest.fixture(scope="module")
def custom_basis_file(simulated):
    """``cheb2`` written as a custom ``softshape-basis/1`` file named ``learned`` (17 samples)."""
    path = simulated.parent / "learned.json"
    save_basis(path, make_basis("cheb2", BR2), s_mm=np.linspace(0.0, BR2.length_mm, 17), name="learned")
    return path


@pytest.mark.slow  # one compilation per basis: ~20 s each on two cores
@pytest.mark.parametrize("name", ["pwc1", "pwc3", "poly2", "cheb2", "fourier1", "lin3", "custom"])
def test_basis_option_accepts_every_family_and_a_basis_file(simulated, custom_basis_file, tmp_path, name):
    arm = load_dataset(simulated).arm
    if name == "custom":
        option, expected_name, count = custom_basis_file, "learned", 6
    else:
        option, expected_name, count = name, name, make_basis(name, arm).num_coefficients
    results = tmp_path / "results.json"
    code, out, err = _main(["reconstruct", simulated, "--basis", option, "--out", results])
    assert code == 0, err
    assert SUMMARY.match(out) and f"basis {expected_name}, {count} coefficients" in out
    _check_document(json.loads(results.read_text()), load_dataset(simulated), expected_name, count)


# --- refusals -------------------------------------------------------------------------------------------------


def _copy_with(simulated: Path, folder: Path, edit) -> Path:
    shutil.copytree(simulated, folder)
    document = json.loads((folder / "dataset.json").read_text())
    edit(document)
    (folder / "dataset.json").write_text(json.dumps(document))
    return folder


def _refused(argv, results: Path, *words: str) -> None:
    siblings = set(results.parent.iterdir()) if results.parent.exists() else set()
    code, out, err = _main([*argv, "--out", results])
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("softshape: error:"), err
    assert "Traceback" not in err
    for word in words:
        assert word in lines[0], (word, lines[0])
    assert not results.exists()
    if results.parent.exists():
        assert set(results.parent.iterdir()) == siblings  # nor any temporary file


def test_refuses_a_null_base_pose(simulated, tmp_path):
    folder = _copy_with(simulated, tmp_path / "no_base", lambda d: d.update(base_pose=None))
    _refused(["reconstruct", folder], tmp_path / "R.json", "base_pose")


def test_refuses_an_unknown_basis_name(simulated, tmp_path):
    _refused(["reconstruct", simulated, "--basis", "spline7"], tmp_path / "R.json", "unknown basis", "spline7")


def test_refuses_a_missing_basis_file(simulated, tmp_path):
    _refused(["reconstruct", simulated, "--basis", tmp_path / "nowhere.json"], tmp_path / "R.json",
             "nowhere.json")


def test_refuses_a_dataset_of_the_wrong_format(simulated, tmp_path):
    folder = _copy_with(simulated, tmp_path / "wrong", lambda d: d.update(format="softshape-dataset/9"))
    _refused(["reconstruct", folder], tmp_path / "R.json", "dataset.json", "format")


def test_refuses_a_dataset_json_that_is_not_json(simulated, tmp_path):
    folder = tmp_path / "broken"
    shutil.copytree(simulated, folder)
    (folder / "dataset.json").write_text('{"format": "softshape-dataset/1", "frames": [')
    _refused(["reconstruct", folder], tmp_path / "R.json", "dataset.json", "not valid JSON")


def test_refuses_a_malformed_frame(simulated, tmp_path):
    def shorten(document):
        document["frames"][1]["left_px"] = document["frames"][1]["left_px"][:3]

    folder = _copy_with(simulated, tmp_path / "short", shorten)
    _refused(["reconstruct", folder], tmp_path / "R.json", "left_px", "b00_t01")


def test_refuses_a_missing_dataset_folder(tmp_path):
    _refused(["reconstruct", tmp_path / "does_not_exist"], tmp_path / "R.json", "does_not_exist")


def test_refusal_leaves_the_default_results_path_unwritten(simulated, tmp_path):
    folder = _copy_with(simulated, tmp_path / "no_base", lambda d: d.update(base_pose=None))
    code, _, err = _main(["reconstruct", folder])
    assert code == 2 and "base_pose" in err
    assert not (folder / "results.json").exists()


def test_help_runs_as_a_real_subprocess():
    done = subprocess.run([sys.executable, "-m", "softshape_jax.cli", "--help"], capture_output=True, text=True,
                          timeout=120)
    assert done.returncode == 0, done.stderr
    for command in ("reconstruct", "simulate", "demo"):
        assert command in done.stdout


def _python(code: str, *, interruptible: bool = False) -> subprocess.CompletedProcess:
    """``code`` run by a fresh Python (nothing imported yet), its output captured."""
    argv = _interruptible("-c", code) if interruptible else [sys.executable, "-c", code]
    return subprocess.run(argv, capture_output=True, text=True, timeout=300)


def _interruptible(*argv: str) -> list[str]:
    """``python ARGV`` with Ctrl-C as on a terminal: a shell starts background jobs (a test run among them) with
    SIGINT ignored, which children inherit (then Python never raises KeyboardInterrupt); a small launcher puts the
    default back and execs (no ``preexec_fn``: forking a multithreaded process may deadlock)."""
    launcher = ("import os, signal, sys; signal.signal(signal.SIGINT, signal.SIG_DFL); "
                "os.execv(sys.executable, [sys.executable] + sys.argv[1:])")
    return [sys.executable, "-c", launcher, *argv]


def test_help_of_every_command_loads_no_jax():
    done = _python(
        "import contextlib, io, sys\n"
        "from softshape_jax import cli\n"
        "commands = next(a for a in cli._parser()._actions if a.dest == 'command').choices\n"
        "for argv in [['--help']] + [[name, '--help'] for name in commands]:\n"
        "    with contextlib.redirect_stdout(io.StringIO()):\n"
        "        try:\n"
        "            cli.main(argv)\n"
        "        except SystemExit as exit_:\n"
        "            assert exit_.code == 0, (argv, exit_.code)\n"
        "assert 'reconstruct' in commands and 'simulate' in commands, commands\n"
        "print(sorted(m for m in sys.modules if m.split('.')[0] in ('jax', 'numpy', 'cv2')))\n")
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "[]", done.stdout


def test_the_packages_names_load_on_first_use_in_float64():
    done = _python(
        "import sys\n"
        "import softshape_jax as ss\n"
        "assert 'jax' not in sys.modules\n"
        "assert set(ss.__all__) <= set(dir(ss)) and 'reconstruct' in dir(ss)\n"
        "assert callable(ss.reconstruct) and ss.reconstruct is ss.reconstruction.reconstruct\n"
        "import jax.numpy as jnp\n"
        "assert jnp.zeros(1).dtype == jnp.float64\n"
        "assert all(getattr(ss, name) is not None for name in ss.__all__)\n"
        "try:\n"
        "    ss.no_such_name\n"
        "except AttributeError as error:\n"
        "    print(error)\n")
    assert done.returncode == 0, done.stderr
    assert "no attribute 'no_such_name'" in done.stdout


def test_a_stage_imported_on_its_own_computes_in_float64():
    done = _python("from softshape_jax.geometry import se3_exp\n"
                   "import jax.numpy as jnp\n"
                   "print(se3_exp(jnp.zeros(6)).dtype)\n")
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "float64"


def test_refusal_exit_status_in_a_real_subprocess(tmp_path):
    done = subprocess.run([sys.executable, "-m", "softshape_jax.cli", "reconstruct", str(tmp_path / "missing")],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 2
    assert len(done.stderr.strip().splitlines()) == 1 and "softshape: error:" in done.stderr
    assert not (tmp_path / "results.json").exists()


def test_refuses_a_results_path_that_is_a_folder_before_solving(simulated, tmp_path):
    code, out, err = _main(["reconstruct", simulated, "--out", tmp_path])
    assert code == 2 and out == "" and len(err.strip().splitlines()) == 1
    assert "is a folder" in err and str(tmp_path) in err
    code, _, err = _main(["reconstruct", simulated, "--out", tmp_path / "missing" / "R.json"])
    assert code == 2 and "does not exist" in err


@pytest.mark.parametrize(("argv", "option"), [
    (["simulate", "{tmp}/s", "--noise", "-1"], "--noise"),
    (["simulate", "{tmp}/s", "--dropout", "1.5"], "--dropout"),
    (["simulate", "{tmp}/s", "--markers", "1"], "--markers"),
    (["reconstruct", "{tmp}", "--steps", "0"], "--steps"),
    (["reconstruct", "{tmp}", "--loss-scale", "-1"], "--loss-scale"),
])
def test_out_of_range_options_are_one_line_refusals(tmp_path, argv, option):
    with pytest.raises(SystemExit) as exit_info, contextlib.redirect_stderr(io.StringIO()) as err:
        cli.main([a.format(tmp=tmp_path) for a in argv])
    assert exit_info.value.code == 2
    lines = err.getvalue().strip().splitlines()
    assert len(lines) == 1 and option in lines[0] and "error" in lines[0]
    assert not (tmp_path / "s").exists()


def test_version_is_the_installed_one():
    from importlib.metadata import version

    with pytest.raises(SystemExit) as exit_info, contextlib.redirect_stdout(io.StringIO()) as out:
        cli.main(["--version"])
    assert exit_info.value.code == 0 and out.getvalue().strip() == f"softshape-jax {version('softshape-jax')}"


def _one_line_refusal(argv, *words) -> str:
    code, out, err = _main(argv)
    lines = err.strip().splitlines()
    assert code == 2 and len(lines) == 1 and "Traceback" not in err, err
    for word in words:
        assert word in lines[0], (word, lines[0])
    return lines[0]


@pytest.mark.parametrize("victim", ["dataset.json", "calib_results.txt"])
def test_reconstruct_refuses_an_out_that_would_overwrite_an_input(simulated, tmp_path, victim, fingerprint):
    folder = tmp_path / "d"
    shutil.copytree(simulated, folder)
    before = fingerprint(folder)
    _one_line_refusal(["reconstruct", folder, "--out", folder / victim], "overwrite an input", victim)
    assert fingerprint(folder) == before


def test_a_missing_dataset_is_named_before_any_output(tmp_path):
    line = _one_line_refusal(["reconstruct", tmp_path / "does_not_exist" / "dataset.json"], "does_not_exist")
    assert "--out" not in line


def test_simulate_refuses_a_folder_of_someone_elses_files_unless_forced(tmp_path, fingerprint):
    folder = tmp_path / "mine"
    folder.mkdir()
    (folder / "dataset.json").write_text("{}")
    (folder / "calib_results.txt").write_text("my calibration")
    before = fingerprint(folder)
    _one_line_refusal(["simulate", folder, "--grid", "2"], "not an earlier simulation", "--force")
    assert fingerprint(folder) == before
    from softshape_jax import RigConfig, simulate
    from softshape_jax._errors import InputError

    with pytest.raises(InputError, match="not an earlier simulation"):  # the library refuses too
        simulate(folder, RigConfig(grid=2))
    assert fingerprint(folder) == before
    code, _, err = _main(["simulate", folder, "--grid", "2", "--force"])
    assert code == 0, err
    code, _, err = _main(["simulate", folder, "--grid", "2"])  # an earlier simulation is replaced
    assert code == 0, err


def test_outputs_that_cannot_be_written_are_refused_before_the_work(simulated, tmp_path):
    blocker = tmp_path / "a_file"
    blocker.write_text("in the way")
    _one_line_refusal(["simulate", blocker / "sim"], "a file is in the way")
    _one_line_refusal(["demo", "--out", blocker], "a file is in the way")
    _one_line_refusal(["evaluate", simulated, "--out", blocker / "ev"], "a file is in the way")
    _one_line_refusal(["calibrate", simulated, "--out", simulated], "replace the input folder")
    locked = tmp_path / "locked"
    locked.mkdir()
    if subprocess.run(["chattr", "+i", str(locked)], capture_output=True).returncode != 0:
        pytest.skip("chattr +i is not available to make an unwritable folder")
    try:
        _one_line_refusal(["reconstruct", simulated, "--out", locked / "R.json"], "cannot write here")
        _one_line_refusal(["simulate", locked / "sim"], "cannot write here")
        _one_line_refusal(["calibrate", simulated, "--out", locked / "cal"], "cannot write here")
    finally:
        subprocess.run(["chattr", "-i", str(locked)], check=True)


def test_ctrl_c_exits_130_with_one_line(monkeypatch, tmp_path):
    def interrupted(args):
        raise KeyboardInterrupt

    monkeypatch.setattr(cli, "_cmd_simulate", interrupted)
    code, out, err = _main(["simulate", tmp_path / "sim"])
    assert code == 130 and err.strip() == "softshape: interrupted" and out == ""
    assert not (tmp_path / "sim").exists()


def test_the_command_line_keeps_the_librarys_loss_scale(simulated, monkeypatch, tmp_path):
    import softshape_jax.reconstruction as reconstruction
    from softshape_jax._errors import InputError

    seen = {}

    def recording(dataset, basis, config, **settings):
        seen.update(config=config, **settings)
        raise InputError("stopped by the test")

    monkeypatch.setattr(reconstruction, "reconstruct", recording)
    _one_line_refusal(["reconstruct", simulated, "--out", tmp_path / "R.json", "--loss", "huber"], "stopped")
    default = reconstruction.ReconstructConfig()
    assert seen["config"].loss == "huber" and seen["config"].loss_scale == default.loss_scale
    assert seen["config"].memory_limit_gb is None
    _one_line_refusal(["reconstruct", simulated, "--out", tmp_path / "R.json", "--loss-scale", "3",
                       "--memory-limit", "2.5"], "stopped")
    assert seen["config"].loss_scale == 3.0 and seen["config"].memory_limit_gb == 2.5


def test_reconstruct_refuses_more_steps_than_buy_anything(simulated, tmp_path):
    _refused(["reconstruct", simulated, "--steps", "1000000"], tmp_path / "R.json", "steps", "10000")


def test_reconstruct_refuses_a_run_above_the_memory_limit(simulated, tmp_path):
    _refused(["reconstruct", simulated, "--basis", "poly2", "--steps", "10000", "--memory-limit", "0.001"],
             tmp_path / "R.json", "GB of working memory", "limit of 0.001 GB", "--memory-limit")


SOLVER_ARGS = ["--integrator", "poe", "--steps", "7", "--loss", "cauchy", "--loss-scale", "2.5",
               "--max-iterations", "12", "--cost", "markers+contour"]
SOLVER_SETTINGS = dict(integrator="poe", steps=7, loss="cauchy", loss_scale=2.5, max_iterations=12,
                       cost="markers+contour")


@pytest.mark.parametrize("command, module, function", [
    ("calibrate", "softshape_jax.calibration", "calibrate"),
    ("evaluate", "softshape_jax.evaluation", "evaluate_to_folder"),
])
def test_calibrate_and_evaluate_take_the_solver_options_of_reconstruct(simulated, monkeypatch, tmp_path, command,
                                                                        module, function):
    import importlib

    from softshape_jax._errors import InputError

    seen = {}

    def recording(*args, **kwargs):
        seen["config"] = kwargs.get("config", args[2] if len(args) > 2 else None)
        raise InputError("stopped by the test")

    monkeypatch.setattr(importlib.import_module(module), function, recording)
    _one_line_refusal([command, simulated, "--out", tmp_path / "out", *SOLVER_ARGS], "stopped")
    config = seen["config"]
    assert {name: getattr(config, name) for name in SOLVER_SETTINGS} == SOLVER_SETTINGS


@pytest.mark.parametrize("command", ["reconstruct", "calibrate", "evaluate"])
@pytest.mark.parametrize("cost", ["contour", "markers+contour"])
def test_a_contour_cost_without_images_is_refused_by_every_command(simulated, tmp_path, command, cost):
    out = tmp_path / ("R.json" if command == "reconstruct" else "out")
    _one_line_refusal([command, simulated, "--out", out, "--cost", cost], f"cost {cost}",
                      "no frame has an image or a mask", str(simulated / "dataset.json"))
    assert not out.exists()


def test_help_shows_one_default_per_option_and_none_for_required_ones():
    for command in ("reconstruct", "calibrate", "learn-basis"):
        with pytest.raises(SystemExit), contextlib.redirect_stdout(io.StringIO()) as out:
            cli.main([command, "--help"])
        text = " ".join(out.getvalue().split())
        assert "(default: None)" not in text and "None:" not in text, text
        out_help = text.split("--out OUT")[-1].split(" --")[0]
        assert out_help.count("default") <= 1, out_help


def test_an_edge_far_outside_the_image_is_refused_with_its_frame_and_key(simulated, tmp_path):
    def far(document):
        document["frames"][2]["right_px"][4] = [1e9, 1e9]

    folder = _copy_with(simulated, tmp_path / "far", far)
    frame_id = json.loads((folder / "dataset.json").read_text())["frames"][2]["id"]
    _refused(["reconstruct", folder], tmp_path / "R.json", "right_px[4]", frame_id, "outside the")


def test_evaluate_scores_each_basis_once(simulated, monkeypatch, tmp_path):
    import softshape_jax.evaluation as evaluation
    from softshape_jax._errors import InputError

    seen = []

    def recording(dataset, bases, out, **settings):
        seen.extend(bases)
        raise InputError("stopped by the test")

    monkeypatch.setattr(evaluation, "evaluate_to_folder", recording)
    _one_line_refusal(["evaluate", simulated, "--bases", "pwc2, poly1,pwc2", "--out", tmp_path / "ev"], "stopped")
    assert seen == ["pwc2", "poly1"]


def test_python_users_opt_into_the_same_compilation_cache(tmp_path, monkeypatch):
    import jax

    import softshape_jax as ss

    before = jax.config.jax_compilation_cache_dir
    try:
        assert ss.use_compilation_cache(tmp_path / "cache") == tmp_path / "cache"
        assert jax.config.jax_compilation_cache_dir == str(tmp_path / "cache")
        assert jax.config.jax_persistent_cache_min_compile_time_secs == 0.0  # small programs are kept too
        monkeypatch.setenv("SOFTSHAPE_CACHE_DIR", str(tmp_path / "env"))
        assert ss.use_compilation_cache() == tmp_path / "env"
        monkeypatch.setenv("SOFTSHAPE_CACHE_DIR", "")
        assert ss.use_compilation_cache() is None
    finally:
        jax.config.update("jax_compilation_cache_dir", before)


def _png(path: Path) -> np.ndarray:
    import cv2

    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    assert image is not None and image.std() > 10  # something is drawn, not a blank canvas
    return image


def test_reconstruct_figures_draw_every_frames_backbone(simulated, tmp_path):
    figures = tmp_path / "figures"
    code, out, err = _main(["reconstruct", simulated, "--basis", "pwc2", "--out", tmp_path / "R.json",
                            "--figures", figures])
    assert code == 0, err
    _png(figures / "shapes_3d.png")
    assert sorted(p.name for p in figures.iterdir()) == ["shapes_3d.png"]  # no image, no overlay
    assert f"wrote {figures / 'shapes_3d.png'}" in out


def test_reconstruct_figures_overlay_the_frames_that_have_images(simulated_rig, tmp_path):
    folder = simulated_rig(3, 14, images=True)
    figures = tmp_path / "figures"
    code, out, err = _main(["reconstruct", folder, "--basis", "pwc2", "--out", tmp_path / "R.json",
                            "--figures", figures])
    assert code == 0, err
    ids = [frame["id"] for frame in json.loads((folder / "dataset.json").read_text())["frames"]]
    assert sorted(p.name for p in (figures / "overlays").iterdir()) == sorted(f"{i}.png" for i in ids)
    _png(figures / "shapes_3d.png")
    for path in (figures / "overlays").iterdir():
        blue, green, red = np.moveaxis(_png(path).astype(int), -1, 0)
        # Every frame has its edges, and its overlay still draws the outline found in its image (green).
        assert np.sum((green > 180) & (blue < 130) & (red < 130)) > 20, path.name
    assert f"wrote {len(ids)} overlays to {figures / 'overlays'}" in out


def test_reconstruct_extracts_and_reports_a_second_camera_without_edges(simulated_rig, tmp_path):
    """Only the second camera's edges are missing: the command extracts them from its images and says so (the
    decision is every view's, not the first one's)."""
    source = simulated_rig(2, 3, cameras=2, pixel_noise=0.0, images=True, bend_psi=(0.0, 12.0))
    doc = json.loads((source / "dataset.json").read_text())
    for frame in doc["frames"]:
        frame["views"]["cam1"].pop("left_px"), frame["views"]["cam1"].pop("right_px")
    folder = tmp_path / "second_without_edges"
    shutil.copytree(source, folder)
    (folder / "dataset.json").write_text(json.dumps(doc))
    code, out, err = _main(["reconstruct", folder, "--basis", "pwc2", "--out", tmp_path / "R.json"])
    assert code == 0, err
    count = len(doc["frames"])
    assert "camera cam0: extracted" not in out and f"camera cam1: extracted {count} frames from their images" in out
    assert f"{count} frames, {count} converged" in out


def test_reconstruct_of_a_mask_alone_says_to_fit_the_outline(tmp_path):
    """A mask shows no markers: the markers cost solves nothing, and the summary says what would."""
    source = SHARED / "realdata" / "moss_mask"
    if not source.is_dir():
        pytest.skip(absent(source))
    folder = tmp_path / "moss_mask"
    shutil.copytree(source, folder)
    code, out, err = _main(["reconstruct", folder, "--out", tmp_path / "R.json"])
    assert code == 0, err
    assert "extracted 1 frame from its image: 0 of 8 markers found" in out
    assert "1 frame, 0 converged, no RMS" in out and "--cost contour fits the arm's outline" in out


def test_reconstruct_figures_are_refused_before_the_work_and_nothing_is_written(simulated, tmp_path):
    blocker = tmp_path / "a_file"
    blocker.write_text("in the way")
    _refused(["reconstruct", simulated, "--figures", blocker / "figures"], tmp_path / "R.json",
             "a file is in the way: --figures takes a folder")
    _refused(["reconstruct", simulated, "--overlay", blocker], tmp_path / "R.json",
             "a file is in the way: --overlay takes a folder")
    _refused(["reconstruct", simulated, "--overlay", tmp_path / "overlays"], tmp_path / "R.json",
             "no frame has one")  # (the simulated set has no images)
    _refused(["reconstruct", simulated, "--figures", tmp_path / "mistyped" / "figures"], tmp_path / "R.json",
             "the folder for --figures does not exist", str(tmp_path / "mistyped"))
    assert not (tmp_path / "mistyped").exists()
    _refused(["reconstruct", simulated, "--figures", simulated], tmp_path / "R.json", "replace the input folder")
    folder = _copy_with(simulated, tmp_path / "no_base", lambda d: d.update(base_pose=None))
    _refused(["reconstruct", folder, "--figures", tmp_path / "figures"], tmp_path / "R.json", "base_pose")
    assert not (tmp_path / "figures").exists()


@pytest.mark.parametrize(("argv", "named"), [
    (["reconstruct", "missing"], "missing"),
    (["reconstruct", "{sim}", "--basis", "missing.json", "--out", "R.json"], "missing.json"),
    (["reconstruct", "{sim}", "--out", "."], ""),
    (["reconstruct", "{sim}", "--out", "no/R.json"], "no"),
    (["simulate", "a_file/sim"], "a_file"),
    (["calibrate", "copy", "--out", "copy"], "copy"),
])
def test_refusals_name_relative_paths_absolutely(simulated, tmp_path, monkeypatch, fingerprint, argv, named):
    shutil.copytree(simulated, tmp_path / "copy")
    (tmp_path / "a_file").write_text("in the way")
    before = fingerprint(tmp_path)
    monkeypatch.chdir(tmp_path)
    line = _one_line_refusal([a.format(sim=simulated) for a in argv])
    assert f" {tmp_path / named}".rstrip("/") + ":" in line, line
    assert fingerprint(tmp_path) == before


# --- progress bars: on a terminal only ----------------------------------------------------------------------------


@pytest.mark.parametrize(("module", "function", "argv"), [
    ("calibration", "calibrate", ["calibrate", "{sim}", "--out", "{tmp}/cal"]),
    ("evaluation", "evaluate_to_folder", ["evaluate", "{sim}", "--out", "{tmp}/ev"]),
    ("simulation", "simulate", ["simulate", "{tmp}/sim"]),
    ("reconstruction", "reconstruct", ["reconstruct", "{sim}", "--out", "{tmp}/R.json"]),
])
def test_commands_pass_the_terminal_policy_to_the_library(simulated, tmp_path, monkeypatch, module, function, argv):
    import importlib

    from softshape_jax._errors import InputError

    seen = []

    def recording(*args, progress=None, **settings):
        config = next((a for a in args if hasattr(a, "progress")), None)
        seen.append(config.progress if progress is None else progress)
        raise InputError("stopped by the test")

    monkeypatch.setattr(importlib.import_module(f"softshape_jax.{module}"), function, recording)
    for interactive in (True, False):
        monkeypatch.setattr(cli, "_interactive", lambda interactive=interactive: interactive)
        _one_line_refusal([a.format(sim=simulated, tmp=tmp_path) for a in argv], "stopped")
    assert seen == [True, False]


def test_calibrate_and_evaluate_draw_their_bars_when_asked(simulated, monkeypatch, capsys):
    """The library's ``progress`` flags, with the solves replaced by stand-ins (the bars, not the numbers)."""
    import types

    import softshape_jax.calibration._calibrate as calibrating
    import softshape_jax.evaluation._evaluate as evaluating
    from softshape_jax import Calibration, calibrate, evaluate

    dataset = load_dataset(simulated)
    stand_in = types.SimpleNamespace(rms_px=np.ones(dataset.num_frames), converged=np.ones(dataset.num_frames, bool),
                                     tip_pose=np.repeat(np.eye(4)[None], dataset.num_frames, axis=0))
    monkeypatch.setattr(calibrating, "reconstruct", lambda *args, **kwargs: stand_in)
    monkeypatch.setattr(calibrating, "_tracker_transforms", lambda *args: (np.eye(4), np.eye(4), 1.0))
    monkeypatch.setattr(evaluating, "reconstruct", lambda *args, **kwargs: stand_in)
    for progress in (False, True):
        found = calibrate(dataset, progress=progress)
        evaluate(dataset, Calibration(found.base_pose, 1.0, np.eye(4), np.eye(4), 1.0), ["pwc1", "pwc2"],
                 progress=progress)
        bars = capsys.readouterr().err
        if progress:
            assert "calibrate: 100%" in bars and "2/2" in bars and "evaluate: 100%" in bars, bars
        else:
            assert bars == ""


def _simulate_with_stderr_on(stderr, folder: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "softshape_jax.cli", "simulate", str(folder), "--grid", "2",
                           "--images"], stdout=subprocess.PIPE, stderr=stderr, timeout=300)


def test_simulate_draws_a_bar_on_a_terminal_and_none_into_a_redirected_log(tmp_path):
    import fcntl
    import os
    import pty
    import struct
    import termios

    with open(tmp_path / "log", "wb") as log:
        assert _simulate_with_stderr_on(log, tmp_path / "to_log").returncode == 0
    assert (tmp_path / "log").read_bytes() == b""
    leader, follower = pty.openpty()
    fcntl.ioctl(follower, termios.TIOCSWINSZ, struct.pack("HHHH", 24, 80, 0, 0))  # a new terminal is 0 columns wide
    try:
        done = _simulate_with_stderr_on(follower, tmp_path / "to_terminal")
        os.close(follower)
        drawn = b""
        with contextlib.suppress(OSError):  # Linux answers EIO once the terminal's other end is closed and read
            while chunk := os.read(leader, 65536):
                drawn += chunk
    finally:
        os.close(leader)
    assert done.returncode == 0
    assert b"\r" in drawn and b"simulate: 100%" in drawn and b"4/4" in drawn, drawn


def test_a_real_ctrl_c_while_rendering_exits_130_with_one_line_and_writes_nothing(tmp_path):
    """SIGINT once the first image of ``simulate --images`` is on disk (its temporary folder), not after a delay."""
    import signal
    import time

    out = tmp_path / "sim"
    running = subprocess.Popen(_interruptible("-m", "softshape_jax.cli", "simulate", str(out), "--grid", "6",
                                              "--images"), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        while running.poll() is None and not list(tmp_path.glob(".sim.*/images/*.jpg")):
            time.sleep(0.01)
        running.send_signal(signal.SIGINT)
        _, err = running.communicate(timeout=120)
    finally:
        running.kill()
    assert running.returncode == 130, err
    assert err.strip() == "softshape: interrupted", err
    assert list(tmp_path.iterdir()) == []  # neither the folder nor its temporary sibling


def test_a_ctrl_c_that_python_would_only_report_still_ends_the_command():
    """A KeyboardInterrupt raised where Python cannot propagate it (a garbage-collector callback, here a
    ``__del__``), which Python only prints as "Exception ignored" with a traceback, still ends the command
    (exit 130, not 0)."""
    done = _python(
        "import sys, time\n"
        "from softshape_jax import cli\n"
        "class Interrupted:\n"
        "    def __del__(self):\n"
        "        raise KeyboardInterrupt\n"
        "def work(args):\n"
        "    Interrupted()\n"
        "    for _ in range(6000):  # the signal sent again ends this loop long before it runs out\n"
        "        time.sleep(0.01)\n"
        "cli._cmd_simulate = work\n"
        "sys.exit(cli.main(['simulate', 'unused']))\n", interruptible=True)
    assert done.returncode == 130, done.stderr
    assert done.stderr.strip() == "softshape: interrupted", done.stderr
