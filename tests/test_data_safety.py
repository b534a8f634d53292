"""Never lose a user's data: run names, --overwrite only of our own folders, validation before
writing, partial folders renamed into place (a killed run leaves no half folder), atomic writers,
torn files refused, chains never silently reset, posteriors reproducible across processes."""

import os
import signal
import subprocess
import sys
import textwrap
import time
import types
import warnings
from pathlib import Path

import numpy as np
import pytest

from vrr_jax import io
from vrr_jax.cli import main
from vrr_jax.config import ConfigError, load_config
from vrr_jax.runner import RUN_MARKER, run_config

SMALL = {"scene": {"name": "eye-chart", "downsample": 4}, "optics": {"n_rays": 2000}}


def _cfg(tmp_path, name="r", **extra):
    return load_config({"name": name, "output_dir": str(tmp_path / "runs"), **SMALL, **extra})


@pytest.mark.parametrize("name", ["..", ".", "", "/etc", "../x", "a/b", ".hidden", "a\\b", "x" * 129])
def test_run_names_are_one_safe_path_component(tmp_path, name):
    with pytest.raises(ConfigError, match="name"):
        _cfg(tmp_path, name=name)
    with pytest.raises(ConfigError, match="safe run-folder name"):  # the same from a command-line override
        load_config({}, [f"name={name}"]) if name else load_config({}, ["name=''"])


def test_overwrite_never_deletes_a_folder_the_runner_did_not_make(tmp_path, capsys):
    user = tmp_path / "runs" / "r"
    user.mkdir(parents=True)
    (user / "thesis.tex").write_text("years of work")
    with pytest.raises(FileExistsError, match="not made by vrr run"):
        run_config(_cfg(tmp_path), overwrite=True)
    assert (user / "thesis.tex").read_text() == "years of work"
    cfg_file = tmp_path / "c.yaml"
    cfg_file.write_text(f"name: r\noutput_dir: {tmp_path / 'runs'}\nscene: {{name: eye-chart, downsample: 4}}\n")
    assert main(["run", str(cfg_file), "--overwrite"]) == 2
    assert "not made by vrr run" in capsys.readouterr().err
    assert (user / "thesis.tex").exists()
    # The working directory is never a run folder: name '..' is refused before anything happens.
    assert main(["run", str(cfg_file), "name=..", "--overwrite"]) == 2
    assert (user / "thesis.tex").exists() and cfg_file.exists()


def test_overwrite_replaces_our_own_run_only_when_the_new_one_is_complete(tmp_path, monkeypatch):
    import vrr_jax.runner as runner

    root = run_config(_cfg(tmp_path))
    assert (root / RUN_MARKER).is_file() and (root / "metrics.json").is_file()
    first = (root / "config.yaml").read_text()
    with pytest.raises(FileExistsError, match="exists"):
        run_config(_cfg(tmp_path))
    # A replacement run that fails half-way leaves the old run as it was.
    real = runner._run_one

    def fails_half_way(config, folder, inputs, bar):
        io.write_text(folder / "config.yaml", "half")
        raise RuntimeError("power cut")

    monkeypatch.setattr(runner, "_run_one", fails_half_way)
    with pytest.raises(RuntimeError, match="power cut"):
        run_config(_cfg(tmp_path, rendering={"focus_m": 1.0}), overwrite=True)
    monkeypatch.setattr(runner, "_run_one", real)
    assert (root / "config.yaml").read_text() == first and (root / "metrics.json").is_file()
    again = run_config(_cfg(tmp_path, rendering={"focus_m": 2.0}), overwrite=True)
    assert again == root and "focus_m: 2.0" in (root / "config.yaml").read_text()
    assert [p.name for p in (tmp_path / "runs").iterdir()] == ["r"]  # no partial or replaced folders left


@pytest.mark.parametrize("bad", [
    {"rendering": {"focus_m": -1.0}},
    {"rendering": {"max_layers": 0}},
    {"optics": {"psf_method": "histogramm"}},
    {"eye": {"preset": "no-such-eye"}},
    {"eye": {"file": "missing-eye.json"}},
    {"scene": {"name": "room", "downsample": 0}},
    {"optics": {"pupil_diameter_mm": float("inf")}},
    {"sweep": {"rendering.focus_m": [1.0, 0.0]}},
])
def test_a_config_error_writes_nothing(tmp_path, bad):
    data = {"name": "bad", "output_dir": str(tmp_path / "runs"), **SMALL}
    for k, v in bad.items():
        data[k] = {**data.get(k, {}), **v}
    with pytest.raises(ConfigError):
        run_config(load_config(data))
    assert not (tmp_path / "runs").exists()


def test_an_input_that_fails_to_load_writes_nothing(tmp_path):
    exr = tmp_path / "scene.exr"
    exr.write_bytes(b"not an exr at all")
    with pytest.raises(ValueError, match="not a readable OpenEXR"):
        run_config(load_config({"name": "x", "output_dir": str(tmp_path / "runs"),
                                "scene": {"file": str(exr), "fov_deg": 10}}))
    assert not (tmp_path / "runs").exists()


def test_a_killed_run_leaves_no_run_folder_and_does_not_block_the_rerun(tmp_path):
    runs = tmp_path / "runs"
    cfg = tmp_path / "k.yaml"
    cfg.write_text(textwrap.dedent(f"""\
        name: k
        output_dir: {runs}
        scene: {{name: room, downsample: 2}}
        optics: {{n_rays: 200000}}
        rendering: {{focus_m: 1.0}}
        """))
    proc = subprocess.Popen([sys.executable, "-m", "vrr_jax.cli", "run", str(cfg)], stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    partial = None
    while time.time() < deadline and proc.poll() is None:
        found = list(runs.glob(".k.partial-*/config.yaml")) if runs.exists() else []
        if found:
            partial = found[0].parent
            break
        time.sleep(0.02)
    assert partial is not None, "the run never started writing"
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert not (runs / "k").exists()  # no folder that looks like a run
    assert partial.exists()
    assert main(["run", str(cfg), "optics.n_rays=2000", "scene.downsample=4", "name=k"]) == 0  # the same run name
    assert (runs / "k" / "metrics.json").is_file()
    assert not partial.exists()  # the dead run's partial folder was cleaned up


def test_writers_are_atomic(tmp_path, monkeypatch):
    path = tmp_path / "seen.png"
    io.write_png(path, np.full((4, 5, 3), 0.5))
    before = path.read_bytes()
    from PIL import Image

    def broken(self, fp, *args, **kwargs):
        Path(fp).write_bytes(b"half an image")
        raise OSError("disk full")

    monkeypatch.setattr(Image.Image, "save", broken)
    with pytest.raises(OSError, match="disk full"):
        io.write_png(path, np.full((4, 5, 3), 0.1))
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["seen.png"]  # no temporary left behind
    with pytest.raises(FileNotFoundError, match="does not exist"):
        io.write_json(tmp_path / "no" / "such" / "f.json", {})
    with pytest.raises(ValueError, match="NaN"):
        io.write_png(tmp_path / "nan.png", np.full((2, 2, 3), np.nan))
    assert not (tmp_path / "nan.png").exists()


def test_a_torn_slope_table_is_refused(tmp_path):
    path = io.write_slopes_csv(tmp_path / "s.csv", [0.0, 1.0], [0.0, 0.5], [0.1, 0.2], [0.3, 0.4567])
    full = path.read_text()
    assert io.read_slopes_csv(path)["slope_y_mrad"][1] == pytest.approx(0.4567)
    path.write_text(full[:-3])  # cut inside the last number
    with pytest.raises(ValueError, match="truncated"):
        io.read_slopes_csv(path)
    path.write_text(full.rsplit(",", 1)[0] + "\n")  # a row missing its last field
    with pytest.raises(ValueError, match="line 3"):
        io.read_slopes_csv(path)


def _gaussian_fit():
    """A stand-in ImageFit with a 3-parameter Gaussian likelihood (the sampler needs nothing else)."""
    import jax.numpy as jnp

    return types.SimpleNamespace(zernike_um=np.zeros(4), theta=np.zeros(3), covariance=np.eye(3) * 0.01,
                                 parameter_names=("c3", "gain", "offset"),
                                 neg_log_likelihood_at=lambda t: 0.5 * jnp.sum(t * t) / 0.01)


def test_an_existing_chain_is_never_reset_silently(tmp_path, capsys):
    import jax

    from vrr_jax.posterior import sample_posterior

    chain = tmp_path / "chain.h5"
    fit = _gaussian_fit()
    with pytest.warns(UserWarning):
        sample_posterior(fit, n_walkers=8, n_steps=20, key=jax.random.key(0), backend_path=chain, progress=False)
    size = chain.stat().st_size
    with pytest.raises(FileExistsError, match="resume"):
        sample_posterior(fit, n_walkers=8, n_steps=20, key=jax.random.key(0), backend_path=chain, progress=False)
    assert chain.stat().st_size == size
    with pytest.warns(UserWarning):
        more = sample_posterior(fit, n_walkers=8, n_steps=10, key=jax.random.key(0), backend_path=chain,
                                resume=True, progress=False)
    assert more.n_steps == 30
    with pytest.warns(UserWarning):
        fresh = sample_posterior(fit, n_walkers=8, n_steps=10, key=jax.random.key(0), backend_path=chain,
                                 overwrite=True, progress=False)
    assert fresh.n_steps == 10 and sorted(p.name for p in tmp_path.iterdir()) == ["chain.h5"]
    with pytest.raises(ValueError, match="n_steps"):
        sample_posterior(fit, n_walkers=8, n_steps=0, key=jax.random.key(0), progress=False)
    # The CLI refuses before any fitting starts, and says how to go on.
    fit_json = tmp_path / "fit.json"
    fit_json.write_text("{}")
    assert main(["sample", str(fit_json), "-o", str(chain)]) == 2
    assert "--resume" in capsys.readouterr().err and chain.stat().st_size > 0
    not_h5 = tmp_path / "notes.h5"
    not_h5.write_text("my notes")
    assert main(["sample", str(fit_json), "-o", str(not_h5), "--resume"]) == 2
    assert "not an HDF5" in capsys.readouterr().err and not_h5.read_text() == "my notes"


def test_posterior_is_reproducible_across_processes(tmp_path):
    script = textwrap.dedent(f"""
        import sys, hashlib, warnings
        sys.path.insert(0, {str(Path(__file__).parent)!r})
        import jax, numpy as np
        from test_data_safety import _gaussian_fit
        from vrr_jax.posterior import sample_posterior
        warnings.simplefilter("ignore")
        r = sample_posterior(_gaussian_fit(), n_walkers=8, n_steps=40, key=jax.random.key(7), progress=False)
        print(hashlib.sha256(np.ascontiguousarray(r.samples).tobytes()).hexdigest())
        """)
    env = {**os.environ, "PYTHONHASHSEED": "random"}
    outs = [subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, env=env, check=True,
                           timeout=300).stdout.strip() for _ in range(2)]
    assert len(outs[0]) == 64 and outs[0] == outs[1]


def test_sampling_stops_at_the_convergence_target_within_its_budget(tmp_path):
    """n_steps is a budget: sampling stops once the chain is 50 τ_max long, and the chain it stops with
    is the first part of the one the whole budget gives (same state and random stream)."""
    import jax

    from vrr_jax.posterior import sample_posterior

    fit = _gaussian_fit()
    early = sample_posterior(fit, n_walkers=8, n_steps=20_000, key=jax.random.key(3), progress=False,
                             check_every=50, backend_path=tmp_path / "early.h5")
    assert early.converged and early.n_steps < 20_000 and early.n_steps % 50 == 0
    assert early.n_steps >= 50 * early.tau.max()
    whole = sample_posterior(fit, n_walkers=8, n_steps=early.n_steps, key=jax.random.key(3), progress=False,
                             target_tau=None, backend_path=tmp_path / "full.h5")  # one block, no checks
    import emcee

    a = emcee.backends.HDFBackend(str(tmp_path / "early.h5"), read_only=True).get_chain()
    b = emcee.backends.HDFBackend(str(tmp_path / "full.h5"), read_only=True).get_chain()
    np.testing.assert_array_equal(a, b)
    assert whole.n_steps == early.n_steps and whole.converged


def test_a_resumed_chain_continues_the_unbroken_one_across_the_recentring(tmp_path):
    """The Laplace proposal is re-centred at step RECENTRE_AT_STEP; a chain stopped before it, or
    after it, and resumed, is the chain one unbroken run gives (saved random state, same kernel)."""
    import emcee
    import jax

    from vrr_jax.posterior import RECENTRE_AT_STEP, sample_posterior

    fit = _gaussian_fit()
    total = RECENTRE_AT_STEP + 30
    run = dict(n_walkers=8, key=jax.random.key(5), progress=False, target_tau=None)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # short chains: "shorter than 50 τ"
        sample_posterior(fit, n_steps=total, backend_path=tmp_path / "whole.h5", **run)
    whole = emcee.backends.HDFBackend(str(tmp_path / "whole.h5"), read_only=True).get_chain()
    for first in (RECENTRE_AT_STEP - 20, RECENTRE_AT_STEP + 10):
        path = tmp_path / f"split{first}.h5"
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)
            sample_posterior(fit, n_steps=first, backend_path=path, **run)
            sample_posterior(fit, n_steps=total - first, backend_path=path, resume=True, **run)
        np.testing.assert_array_equal(emcee.backends.HDFBackend(str(path), read_only=True).get_chain(), whole)


def test_the_laplace_proposal_recentres_each_mode_on_its_own_samples():
    from vrr_jax.posterior import LaplaceProposal

    proposal = LaplaceProposal(np.array([0.5, 0.5]), np.array([[-3.0, 0.0], [3.0, 0.0]]), np.stack([np.eye(2)] * 2))
    rng = np.random.default_rng(0)
    samples = np.concatenate([rng.normal(size=(400, 2)) + [-2.5, 0.4], rng.normal(size=(5, 2)) + [3.0, 0.0]])
    proposal.recentre(samples)
    np.testing.assert_allclose(proposal.means[0], [-2.5, 0.4], atol=0.15)  # 400 samples: moved to their mean
    np.testing.assert_array_equal(proposal.means[1], [3.0, 0.0])  # 5 < 4 P samples: left where it was
