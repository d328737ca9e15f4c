"""The closed loop owns its timing: ClosedLoop.rollout_config derives ctrl_every from the
loop's sample time and refuses a plant step that does not divide it, and every caller
(run_sweep, the tuners' Problem, the CLI) goes through it."""

import pytest

import ripjax
from ripjax.cli import main
from ripjax.closed_loop import build
from ripjax.sweep import run_sweep
from tuning import FitnessConfig, FitnessError, Problem, space_preset


@pytest.fixture(scope="module")
def loop():
    cl = build("lqg", ripjax.preset("qube2"), preset_name="qube2")
    assert cl.ctrl_dt == 2e-3  # the documented default sample time (docs/controllers.md)
    return cl


@pytest.mark.parametrize("dt, every", [(1e-3, 2), (5e-4, 4), (2e-3, 1), (2.5e-4, 8)])
def test_rollout_config_keeps_the_sample_time(loop, dt, every):
    cfg = loop.rollout_config(1.0, dt=dt, save_every=1)
    assert (cfg.dt, cfg.ctrl_every, cfg.save_every, cfg.duration) == (dt, every, 1, 1.0)
    assert cfg.ctrl_dt == pytest.approx(2e-3, rel=1e-12)


@pytest.mark.parametrize("dt", [1.25e-3, 3e-3, 7e-4, 0.0, -1e-3, float("nan")])
def test_rollout_config_refuses_a_step_that_does_not_divide_ctrl_dt(loop, dt):
    with pytest.raises(ValueError, match=r"ctrl_dt = 0\.002 s must be an integer multiple of the plant step dt"):
        loop.rollout_config(1.0, dt=dt)


def test_run_sweep_refuses_a_2ms_design_at_1_25ms(loop):
    # before: ctrl_every = round(0.002 / 0.00125) = 2, i.e. the 2 ms design ran at 2.5 ms
    with pytest.raises(ValueError, match=r"ctrl_dt = 0\.002 s .* dt = 0\.00125 s"):
        run_sweep(loop, ripjax.preset("qube2"), None, n=4, duration=0.5, dt=1.25e-3, progress=None, plot=False)


def test_tuning_problem_refuses_it():
    space = space_preset("thesis", "pd+lqr")
    pd = build("pd+lqr", ripjax.preset("rotpen"), preset_name="rotpen")
    with pytest.raises(FitnessError, match=r"ctrl_dt = 0\.002 s .* dt = 0\.00125 s"):
        Problem(pd, space, ripjax.preset("rotpen"), FitnessConfig(dt=1.25e-3), preset_name="rotpen")


@pytest.mark.parametrize("command", ["simulate", "sweep"])
def test_cli_refuses_it_in_one_line(capsys, command):
    assert main([command, "--controller", "lqg", "--dt", "0.00125", "--duration", "0.5"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "ctrl_dt = 0.002 s" in err and "dt = 0.00125 s" in err, err
