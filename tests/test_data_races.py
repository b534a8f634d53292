"""Lose nothing when two runs race, a process is killed mid-rename or the disk fills; check every
output before work; a fit file is validated like a fresh fit (issue 32).

Kills are real ``SIGKILL``s of real subprocesses at the moment named; the race is two processes;
a full disk is a 1 MiB tmpfs where this machine lets root mount one (else the test says so and a
mocked ``ENOSPC`` stands in)."""

from __future__ import annotations

import contextlib
import errno
import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from vrr_jax import io
from vrr_jax.cli import main
from vrr_jax.config import ConfigError, load_config
from vrr_jax.runner import RUN_MARKER, run_config
from vrr_jax.safe_files import Claim, ClaimError, check_output_paths, rename_noreplace

SMALL = {"scene": {"name": "eye-chart", "downsample": 4}, "optics": {"n_rays": 2000}}


def _cfg(tmp_path, name="r", **extra):
    return load_config({"name": name, "output_dir": str(tmp_path / "runs"), **SMALL, **extra})


def _dead_pid() -> int:
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


def _python(code: str, **kwargs) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-c", textwrap.dedent(code)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, **kwargs)


# --- primitives -------------------------------------------------------------------------------
def test_rename_noreplace_never_replaces_a_file_or_a_folder_even_an_empty_one(tmp_path):
    src = tmp_path / "src"
    src.mkdir()
    (src / "a").write_text("new")
    for existing in ("empty-folder", "file"):
        dst = tmp_path / existing
        dst.mkdir() if existing == "empty-folder" else dst.write_text("user's")
        with pytest.raises(FileExistsError):
            rename_noreplace(src, dst)
        assert src.exists() and dst.exists()
    rename_noreplace(src, tmp_path / "free")
    assert (tmp_path / "free" / "a").read_text() == "new" and not src.exists()


def test_a_claim_is_exclusive_between_processes_and_taken_over_from_a_dead_one(tmp_path):
    lock = tmp_path / ".x.lock"
    holder = _python(f"""
        import sys, time
        from vrr_jax.safe_files import Claim
        c = Claim({str(lock)!r}, what="the holder").acquire()
        print("held", flush=True)
        time.sleep(60)
        """)
    assert holder.stdout.readline().strip() == "held"
    try:
        with pytest.raises(ClaimError, match="the holder"):
            Claim(lock, what="second").acquire()
    finally:
        holder.send_signal(signal.SIGKILL)
        holder.wait()
    with Claim(lock, what="after the kill"):  # the dead holder's claim is taken over
        assert json.loads(lock.read_text())["pid"] == os.getpid()
    assert not lock.exists()


def test_output_checks_refuse_an_input_a_duplicate_a_folder_and_a_missing_folder(tmp_path):
    photo = tmp_path / "photo.png"
    photo.write_bytes(b"x")
    with pytest.raises(ValueError, match="is the input --observed"):
        check_output_paths({"-o": tmp_path / "photo.png"}, {"--observed": photo})
    with pytest.raises(ValueError, match="same file"):
        check_output_paths({"-o": tmp_path / "a.npy", "--reference": tmp_path / "a.npy"})
    with pytest.raises(IsADirectoryError):
        check_output_paths({"-o": tmp_path})
    with pytest.raises(FileNotFoundError, match="does not exist"):
        check_output_paths({"-o": tmp_path / "no" / "f.json"})
    check_output_paths({"-o": tmp_path / "fine.json"}, {"--observed": photo})
    assert sorted(p.name for p in tmp_path.iterdir()) == ["photo.png"]  # the write probe left nothing


@contextlib.contextmanager
def _small_mount(tmp_path, options: str):
    """A 1 MiB tmpfs (``options``: e.g. ``ro``) at ``tmp_path/mnt``, or skip where mounting is not allowed."""
    mnt = tmp_path / "mnt"
    mnt.mkdir()
    made = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size=1m,{options}", "tmpfs", str(mnt)],
                          capture_output=True)
    if made.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here ({made.stderr.decode().strip()[:80]})")
    try:
        yield mnt
    finally:
        subprocess.run(["umount", "-l", str(mnt)], capture_output=True)


def test_a_read_only_folder_is_found_before_any_work(tmp_path, capsys, monkeypatch):
    import vrr_jax.scenes as scenes

    def no_work(*args, **kwargs):
        raise AssertionError("the scene was made before the output folder was checked")

    monkeypatch.setattr(scenes, "load_scene", no_work)
    with _small_mount(tmp_path, "ro") as ro:
        assert main(["scene", "room", "-o", str(ro / "in.exr")]) == 2
        err = capsys.readouterr().err
        assert "cannot be written" in err and "internal error" not in err and len(err.strip().splitlines()) == 1


def test_a_full_disk_is_one_line_exit_2_and_leaves_nothing_under_the_final_name(tmp_path, capsys):
    with _small_mount(tmp_path, "rw") as small:
        with open(small / "filler", "wb", buffering=0) as fh, contextlib.suppress(OSError):
            while True:  # fill the disk to its last block
                fh.write(b"\0" * 4096)
        code = main(["scene", "room", "-o", str(small / "in.exr")])
        err = capsys.readouterr().err
        assert code == 2 and "internal error" not in err and "No space" in err, err
        assert sorted(p.name for p in small.iterdir()) == ["filler"]


def test_a_mocked_enospc_in_any_writer_exits_2(tmp_path, monkeypatch, capsys):
    def full(*args, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(os, "replace", full)
    assert main(["simulate-slopes", "-o", str(tmp_path / "s.csv")]) == 2
    assert "No space left" in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []
    assert main(["--debug", "simulate-slopes", "-o", str(tmp_path / "s.csv")]) == 2  # --debug: same code


def test_a_killed_writer_leaves_no_temporary_past_the_next_write(tmp_path):
    stale = tmp_path / f".seen.png.{_dead_pid()}-abc123.partial.png"  # what a SIGKILL mid-write leaves
    stale.write_bytes(b"half an image")
    live = tmp_path / f".seen.png.{os.getpid()}-def456.partial.png"  # another writer, still running
    live.write_bytes(b"being written")
    io.write_png(tmp_path / "seen.png", np.full((2, 2, 3), 0.5))
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([live.name, "seen.png"])


# --- vrr run: races, fake markers, kills ------------------------------------------------------
def test_two_same_name_runs_at_once_one_is_refused_and_nothing_is_lost(tmp_path):
    runs = tmp_path / "runs"
    cfg = tmp_path / "r.yaml"
    # The first run is made long enough (the room at half size, 2·10⁵ rays) that the second one, started once
    # the first holds the name, meets it still running whatever the machine's load.
    cfg.write_text(f"name: r\noutput_dir: {runs}\nscene: {{name: room, downsample: 2}}\noptics: {{n_rays: 200000}}\n"
                   f"rendering: {{focus_m: 1.0}}\n")
    first = subprocess.Popen([sys.executable, "-m", "vrr_jax.cli", "--quiet", "run", str(cfg)],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 120
    while not (runs / ".r.lock").exists() and time.time() < deadline and first.poll() is None:
        time.sleep(0.01)
    second = subprocess.run([sys.executable, "-m", "vrr_jax.cli", "--quiet", "run", str(cfg)], capture_output=True,
                            text=True, timeout=300)
    first.wait(timeout=300)
    assert first.returncode == 0, first.stderr
    assert second.returncode == 2 and "is using the run name 'r'" in second.stderr, second.stderr
    assert sorted(p.name for p in runs.iterdir()) == ["r"]  # one run, no lock, no partial
    assert json.loads((runs / "r" / RUN_MARKER).read_text())["complete"] is True


def test_a_folder_made_under_the_name_during_a_run_is_kept_and_the_run_lands_beside_it(tmp_path, monkeypatch):
    import vrr_jax.runner as runner

    real = runner._run_one

    def user_meanwhile(config, folder, inputs, bar):
        out = real(config, folder, inputs, bar)
        (tmp_path / "runs" / "r").mkdir()  # the user makes a folder of that name while the run is under way
        (tmp_path / "runs" / "r" / "thesis.tex").write_text("years of work")
        return out

    monkeypatch.setattr(runner, "_run_one", user_meanwhile)
    with pytest.warns(UserWarning, match="written to .*r-2"):
        landed = run_config(_cfg(tmp_path))
    assert landed.name == "r-2" and (landed / "metrics.json").is_file()
    assert (tmp_path / "runs" / "r" / "thesis.tex").read_text() == "years of work"


@pytest.mark.parametrize("fake", ["empty", "symlink", "old-format", "other-name"])
def test_a_marker_without_our_manifest_lets_overwrite_delete_nothing(tmp_path, fake):
    user = tmp_path / "runs" / "r"
    user.mkdir(parents=True)
    (user / "thesis.tex").write_text("years of work")
    marker = user / RUN_MARKER
    if fake == "empty":
        marker.write_text("")
    elif fake == "symlink":
        real = tmp_path / "real_marker"
        real.write_text(json.dumps({"format": "vrr_jax.run/2", "name": "r", "files": {"thesis.tex": 13}}))
        marker.symlink_to(real)
    elif fake == "old-format":
        marker.write_text(json.dumps({"format": "vrr_jax.run/1", "name": "r", "pid": 1}))
    else:
        marker.write_text(json.dumps({"format": "vrr_jax.run/2", "name": "other", "files": {}}))
    with pytest.raises(FileExistsError, match="not made by vrr run"):
        run_config(_cfg(tmp_path), overwrite=True)
    assert (user / "thesis.tex").read_text() == "years of work"


def test_overwrite_refuses_a_run_folder_the_user_added_files_to(tmp_path):
    root = run_config(_cfg(tmp_path))
    record = json.loads((root / RUN_MARKER).read_text())
    assert "metrics.json" in record["files"] and record["complete"]
    (root / "notes.txt").write_text("my analysis")
    with pytest.raises(FileExistsError, match="notes.txt"):
        run_config(_cfg(tmp_path), overwrite=True)
    assert (root / "notes.txt").read_text() == "my analysis"
    (root / "notes.txt").unlink()
    (root / "image.png").write_bytes(b"edited by hand")  # a changed file is not what vrr wrote either
    with pytest.raises(FileExistsError, match="image.png"):
        run_config(_cfg(tmp_path), overwrite=True)


def test_a_kill_between_the_two_renames_of_overwrite_is_rolled_back_by_the_next_run(tmp_path):
    root = run_config(_cfg(tmp_path))
    first = (root / "config.yaml").read_text()
    killer = _python(f"""
        import os, signal
        import vrr_jax.runner as runner
        from vrr_jax.config import load_config
        real, calls = runner.rename_noreplace, []
        def rename_then_die(src, dst):
            real(src, dst)
            calls.append(dst)
            if ".replaced-" in str(dst):  # the old run moved aside; killed before the new one is renamed in
                os.kill(os.getpid(), signal.SIGKILL)
        runner.rename_noreplace = rename_then_die
        cfg = load_config({{"name": "r", "output_dir": {str(tmp_path / 'runs')!r}, **{SMALL!r},
                            "rendering": {{"focus_m": 1.0}}}})
        runner.run_config(cfg, overwrite=True)
        """)
    killer.wait(timeout=300)
    assert killer.returncode == -signal.SIGKILL, killer.stderr.read()
    left = sorted(p.name for p in (tmp_path / "runs").iterdir())
    assert "r" not in left and any(n.startswith(".r.replaced-") for n in left)  # the old run is hidden …
    with pytest.raises(FileExistsError, match="exists"):
        run_config(_cfg(tmp_path))  # … until the next run of the name puts it back
    assert (root / "config.yaml").read_text() == first
    again = run_config(_cfg(tmp_path, rendering={"focus_m": 2.0}), overwrite=True)
    assert "focus_m: 2.0" in (again / "config.yaml").read_text()
    assert sorted(p.name for p in (tmp_path / "runs").iterdir()) == ["r"]


def test_a_replaced_run_left_after_the_new_one_landed_is_removed(tmp_path):
    root = run_config(_cfg(tmp_path))
    old = root.with_name(f".r.replaced-{_dead_pid()}-abcd1234")
    import shutil

    shutil.copytree(root, old)  # as if killed after the new run landed, before the old one was removed
    run_config(_cfg(tmp_path, rendering={"focus_m": 2.0}), overwrite=True)
    assert sorted(p.name for p in (tmp_path / "runs").iterdir()) == ["r"]


# --- fit files ----------------------------------------------------------------------------------
def _synthetic_fit(channels: int = 3):
    """An ImageFit with n_max = 2 (7 parameters) and made-up data: enough to save, load and validate."""
    import jax
    import jax.numpy as jnp

    from vrr_jax.eye import Eye
    from vrr_jax.inverse import FitData, ImageFit
    from vrr_jax.settings import FitSettings

    rng = np.random.default_rng(0)
    sharp = rng.uniform(0.1, 0.9, (12, 12, channels))
    z = np.array([0, 0, 0, 0.01, 0.2, -0.05])
    cov = np.diag([1e-4, 1e-4, 1e-4, 0.01, 0.01, 1e-3, 1e-4])
    settings = FitSettings(n_max=2).replace_flat(psf_method="splat", psf_size=9)
    return ImageFit(Eye(jnp.asarray(z, jnp.float32)), z, np.zeros(2), 1.0, 0.0, 0.01, 10.0, 3, True, cov,
                    ("c3", "c4", "c5", "shift_col_px", "shift_row_px", "gain", "offset"), theta=np.r_[z[3:], 0, 0, 1, 0],
                    fisher_covariance=cov, settings=settings,
                    geometry={"fov_deg": 1.0, "focus_m": 1.5, "pupil_diameter_mm": 6.0,
                              "key_data": np.asarray(jax.random.key_data(jax.random.key(0))).tolist()},
                    data=FitData(sharp, np.full((12, 12), 2.0), sharp[2:10, 2:10]))


def test_a_fit_whose_two_files_come_from_different_saves_is_refused(tmp_path):
    from vrr_jax.inverse import ImageFit

    fit = _synthetic_fit()
    fit.save(tmp_path / "a.json")
    fit.save(tmp_path / "b.json")
    assert ImageFit.load(tmp_path / "a.json").psf_method == fit.psf_method
    os.replace(tmp_path / "b.data.npz", tmp_path / "a.data.npz")  # the old fit with another save's data
    with pytest.raises(ValueError, match="different saves"):
        ImageFit.load(tmp_path / "a.json")


def test_a_kill_between_the_fit_files_leaves_a_pair_that_is_refused_not_mixed(tmp_path):
    fit = _synthetic_fit()
    fit.save(tmp_path / "fit.json")
    proc = _python(f"""
        import os, signal, sys
        sys.path.insert(0, {str(Path(__file__).parent)!r})
        import vrr_jax.io as io
        from test_data_races import _synthetic_fit
        def die(*a, **k):  # the data file is renamed into place; killed before the JSON is
            os.kill(os.getpid(), signal.SIGKILL)
        io.write_json = die
        _synthetic_fit().save({str(tmp_path / 'fit.json')!r})
        """)
    proc.wait(timeout=300)
    assert proc.returncode == -signal.SIGKILL, proc.stderr.read()
    assert main(["sample", str(tmp_path / "fit.json"), "-o", str(tmp_path / "p.h5"), "--steps", "2"]) == 2
    assert not (tmp_path / "p.h5").exists()
    assert not [p for p in tmp_path.iterdir() if ".partial" in p.name]  # the kill left no temporary


def _tamper(path: Path, **changes):
    data = json.loads(path.read_text())
    data.update(changes)
    path.write_text(json.dumps(data))


@pytest.mark.parametrize("defect", ["covariance shape", "indefinite covariance", "nan covariance",
                                    "one-channel photo", "complex scene", "nan photo", "theta size"])
def test_a_fit_file_is_validated_like_a_fresh_fit_before_a_chain_is_made(tmp_path, defect, capsys):
    fit = _synthetic_fit()
    path = fit.save(tmp_path / "fit.json")
    data_path = tmp_path / "fit.data.npz"
    if defect == "covariance shape":
        _tamper(path, covariance=np.eye(6).tolist())
    elif defect == "indefinite covariance":
        cov = np.array(fit.covariance)
        cov[0, 0] = -1.0
        _tamper(path, covariance=cov.tolist())
    elif defect == "nan covariance":
        cov = np.array(fit.covariance)
        cov[1, 1] = np.nan
        _tamper(path, covariance=[[None if np.isnan(v) else v for v in row] for row in cov])
    elif defect == "theta size":
        _tamper(path, theta=[0.0] * 5)
    else:
        with np.load(data_path) as z:
            arrays = {k: z[k] for k in z.files}
        if defect == "one-channel photo":
            arrays["observed"] = arrays["observed"][..., :1]
        elif defect == "complex scene":
            arrays["sharp"] = arrays["sharp"] + 1j
        else:
            arrays["observed"] = np.where(arrays["observed"] > 0.5, np.nan, arrays["observed"])
        with open(data_path, "wb") as fh:
            np.savez(fh, **arrays)
    assert main(["sample", str(path), "-o", str(tmp_path / "post.h5"), "--steps", "2"]) == 2
    err = capsys.readouterr().err
    assert "error:" in err and "internal" not in err and len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / "post.h5").exists()


def test_a_damaged_data_file_is_exit_2(tmp_path, capsys):
    path = _synthetic_fit().save(tmp_path / "fit.json")
    raw = (tmp_path / "fit.data.npz").read_bytes()
    (tmp_path / "fit.data.npz").write_bytes(raw[: len(raw) // 2])
    assert main(["sample", str(path), "-o", str(tmp_path / "post.h5")]) == 2
    assert "not the data of a vrr fit" in capsys.readouterr().err


# --- chains -----------------------------------------------------------------------------------------
from test_data_safety import _gaussian_fit  # noqa: E402  (the 3-parameter Gaussian stand-in fit)


def test_a_failed_fresh_chain_leaves_nothing_and_a_second_sampler_is_refused(tmp_path, monkeypatch):
    import jax

    import vrr_jax.posterior as posterior

    chain = tmp_path / "chain.h5"
    real = posterior._run_until_converged

    def dies(*args, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(posterior, "_run_until_converged", dies)
    with pytest.raises(OSError, match="No space"):
        posterior.sample_posterior(_gaussian_fit(), n_walkers=8, n_steps=20, key=jax.random.key(0),
                                   backend_path=chain, progress=False)
    assert list(tmp_path.iterdir()) == []  # nothing under the final name: the rerun is not blocked
    monkeypatch.setattr(posterior, "_run_until_converged", real)
    with pytest.warns(UserWarning):
        posterior.sample_posterior(_gaussian_fit(), n_walkers=8, n_steps=20, key=jax.random.key(0),
                                   backend_path=chain, progress=False)
    before = chain.read_bytes()
    holder = _python(f"""
        import time
        from vrr_jax.posterior import claim_chain
        from pathlib import Path
        c = claim_chain(Path({str(chain)!r}))
        print("held", flush=True)
        time.sleep(60)
        """)
    assert holder.stdout.readline().strip() == "held"
    try:
        with pytest.raises(ClaimError, match="another sampler"):
            posterior.sample_posterior(_gaussian_fit(), n_walkers=8, n_steps=10, key=jax.random.key(0),
                                       backend_path=chain, resume=True, progress=False)
    finally:
        holder.send_signal(signal.SIGKILL)
        holder.wait()
    assert chain.read_bytes() == before  # refused before writing: no duplicated rows


def test_a_chain_that_will_not_fit_on_the_disk_is_refused_before_it_starts(tmp_path, monkeypatch):
    import shutil

    import jax

    from vrr_jax.posterior import sample_posterior

    monkeypatch.setattr(shutil, "disk_usage", lambda p: shutil._ntuple_diskusage(10 << 30, 10 << 30, 1 << 20))
    with pytest.raises(OSError, match="MB free"):
        sample_posterior(_gaussian_fit(), n_walkers=8, n_steps=100_000, key=jax.random.key(0),
                         backend_path=tmp_path / "c.h5", progress=False)
    assert list(tmp_path.iterdir()) == []


def test_a_chain_of_four_steps_is_summarised_with_a_warning_not_a_crash(tmp_path):
    import jax

    from vrr_jax.posterior import sample_posterior

    with pytest.warns(UserWarning, match="too short|shorter"):
        res = sample_posterior(_gaussian_fit(), n_walkers=8, n_steps=4, key=jax.random.key(0), progress=False,
                               backend_path=tmp_path / "c.h5")
    assert res.n_steps == 4 and not res.converged and res.samples.shape[1] == 3


# --- the CLI's outputs --------------------------------------------------------------------------
def test_an_output_that_is_an_input_is_refused_before_any_work(tmp_path, capsys):
    photo = tmp_path / "fit_residual.png"
    io.write_png(photo, np.full((8, 8, 3), 0.5))
    before = photo.read_bytes()
    scene = tmp_path / "in.exr"
    io.write_exr(scene, np.full((8, 8, 3), 0.5), np.full((8, 8), 2.0))
    assert main(["fit-image", "--sharp", str(scene), "--observed", str(photo), "--fov-deg", "1",
                 "--pupil-diameter-mm", "6", "-o", str(tmp_path / "fit.json")]) == 2
    assert "is the input --observed" in capsys.readouterr().err and photo.read_bytes() == before
    assert not (tmp_path / "fit.json").exists()
    assert main(["simulate-spots", "-o", str(tmp_path / "x.npy"), "--reference", str(tmp_path / "x.npy")]) == 2
    assert "same file" in capsys.readouterr().err and not (tmp_path / "x.npy").exists()
    assert main(["render", "--image", str(scene), "--eye", "lasik-post", "--fov-deg", "1", "-o",
                 str(tmp_path / "in.exr")]) == 2
    assert "is the input --image" in capsys.readouterr().err


# --- configs, settings and inputs ---------------------------------------------------------------
def test_a_yaml_alias_bomb_and_a_huge_sweep_are_refused_before_expansion(tmp_path):
    bomb = ["a: &a [x, x, x, x, x, x, x, x, x, x]"]
    for i, name in enumerate("bcdefghij"):
        prev = "abcdefghij"[i]
        bomb.append(f"{name}: &{name} [*{prev}, *{prev}, *{prev}, *{prev}, *{prev}, *{prev}, *{prev}, *{prev}, *{prev}, *{prev}]")
    bomb.append("sweep: {rendering.focus_m: *j}")
    path = tmp_path / "bomb.yaml"
    path.write_text("\n".join(bomb) + "\n")
    with pytest.raises(ConfigError, match="expands to more than"):  # 10¹⁰ values, refused after counting 10⁵
        load_config(path)
    values = list(np.linspace(0.5, 5, 1000).round(4))
    with pytest.raises(ConfigError, match="at most 1000 combinations"):
        load_config({"name": "s", "sweep": {"rendering.focus_m": values, "optics.n_rays": list(range(16, 1016))}})
    with pytest.raises(ConfigError, match="not valid YAML"):
        load_config({}, ["rendering.focus_m=[1, 2"])


@pytest.mark.parametrize("field, value", [("tile_px", 1e9), ("fill_downsample", 10**9), ("psf_size", 100001),
                                          ("max_steps", 10**12), ("n_rays", 10**12), ("pupil_samples", 10**6)])
def test_every_count_is_bounded(field, value):
    from vrr_jax.settings import FitSettings, SettingsError

    with pytest.raises(SettingsError, match=f"{field}: expected an integer in"):
        FitSettings().replace_flat(**{field: value})


def test_numpy_integers_are_integers():
    from vrr_jax.settings import FitSettings, RenderSettings

    assert FitSettings().replace_flat(max_steps=np.int64(50), psf_size=np.int32(9)).max_steps == 50
    assert type(RenderSettings(max_layers=np.int64(8)).max_layers) is int
    assert load_config({"seed": np.int64(3)}).seed == 3


def test_an_eye_of_100000_coefficients_is_refused():
    from vrr_jax.eye import Eye

    with pytest.raises(ValueError, match="at most 231"):
        Eye.from_dict({"zernike_um": [0.0] * 100_000, "pupil_diameter_mm": 6.0})


def _png(path, array, mode=None):
    from PIL import Image

    Image.fromarray(array, mode).save(path)
    return path


def test_images_are_read_as_what_they_are(tmp_path):
    from PIL import Image

    grey = np.full((4, 5), 128, np.uint8)
    opaque = np.full((4, 5), 255, np.uint8)
    la = io.read_image(_png(tmp_path / "la.png", np.stack([grey, opaque], -1)))
    assert la.shape == (4, 5, 3) and np.allclose(la, io.srgb_to_linear(128 / 255))  # grey, not two channels
    with pytest.raises(ValueError, match="transparent"):
        io.read_image(_png(tmp_path / "la_t.png", np.stack([grey, grey], -1)))
    rgba = io.read_image(_png(tmp_path / "rgba.png", np.dstack([grey, grey, grey, opaque])))
    assert rgba.shape == (4, 5, 3)
    Image.new("CMYK", (5, 4), (0, 255, 255, 0)).save(tmp_path / "red.jpg")  # pure red ink-free C, full M and Y
    red = io.read_image(tmp_path / "red.jpg")
    assert red[..., 0].min() > 0.9 and red[..., 1:].max() < 0.05  # red, not cyan
    p = Image.new("P", (5, 4))
    p.putpalette([0, 0, 255] * 256)
    p.save(tmp_path / "p.png")
    assert io.read_image(tmp_path / "p.png")[0, 0].tolist() == [0.0, 0.0, 1.0]
    g16 = (np.arange(20, dtype=np.uint16).reshape(4, 5) * 3000)
    _png(tmp_path / "g16.png", g16)
    np.testing.assert_allclose(io.read_image(tmp_path / "g16.png")[..., 1], io.srgb_to_linear(g16 / 65535.0))
    np.testing.assert_allclose(io.read_sensor_image(tmp_path / "g16.png"), g16)


def test_an_image_too_large_is_refused_from_its_header(tmp_path, monkeypatch):
    from PIL import Image

    Image.new("L", (13000, 13000)).save(tmp_path / "big.png")  # 169 Mpx, a few hundred kB on disk

    def no_decoding(path):
        raise AssertionError("the pixels were decoded (> 3 GB) before the size was checked")

    monkeypatch.setattr(io, "_pillow_pixels", no_decoding)
    with pytest.raises(ValueError, match="larger than"):
        io.read_image(tmp_path / "big.png")
    Image.new("L", (64, 48)).save(tmp_path / "small.png")
    np.save(tmp_path / "depth.npy", np.ones((40, 64)))
    with pytest.raises(ValueError, match="differ in size"):
        io.read_rgbd(tmp_path / "small.png", tmp_path / "depth.npy")


def test_values_that_overflow_and_nan_outputs_are_refused(tmp_path):
    io.write_exr(tmp_path / "hot.exr", np.full((4, 4, 3), 1e36), np.ones((4, 4)))
    with pytest.raises(ValueError, match="overflows"):
        io.read_rgbd(tmp_path / "hot.exr")
    with pytest.raises(ValueError, match="NaN/inf"):
        io.write_exr(tmp_path / "nan.exr", np.full((4, 4, 3), np.inf))
    assert not (tmp_path / "nan.exr").exists()


def test_nan_coefficients_and_images_raise_under_jit():
    import jax
    import jax.numpy as jnp

    import vrr_jax as vrr
    from vrr_jax.render import plan_render, render_planned

    img = np.full((16, 16, 1), 0.5)
    depth = np.full((16, 16), 2.0)
    setup = plan_render(depth, fov_deg=1.0, width_px=16, pupil_diameter_mm=4.0, focus_m=1.5)
    eye = vrr.Eye(jnp.zeros(6), 4.0)
    f = jax.jit(lambda z, im: render_planned(im, 1 / depth, eye.with_zernike(z), setup, psf_size=5,
                                             psf_method="splat", n_rays=500)[0])
    assert np.isfinite(np.asarray(f(jnp.zeros(6), img))).all()
    with pytest.raises(Exception, match="Zernike coefficients hold NaN"):
        jax.block_until_ready(f(jnp.zeros(6).at[4].set(jnp.nan), img))
    with pytest.raises(Exception, match="image has NaN"):
        jax.block_until_ready(f(jnp.zeros(6), np.where(img > 0, np.nan, img)))
    with pytest.raises(ValueError, match="NaN/inf pixels"):  # eagerly, the same checks as render's
        render_planned(np.full((16, 16, 1), np.nan), 1 / depth, eye, setup, psf_size=5)
