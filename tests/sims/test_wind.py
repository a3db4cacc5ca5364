"""Specifications of the chapter-4 wind sim: a privileged teacher is told the wind; a student
that sees only its recent history infers it, lagging at first; one without memory cannot."""
import inspect
import json

import numpy as np
import pytest

from sims import wind

SEEDS = (0, 1)
EPISODES = 300


@pytest.fixture(scope="module")
def sim(make_sim):
    return make_sim("wind")


@pytest.fixture(scope="module")
def results(sim):
    return {seed: sim.evaluate(wind=0.8, episodes=EPISODES, seed=seed) for seed in SEEDS}


@pytest.mark.slow
@pytest.mark.parametrize("seed", SEEDS)
def test_history_student_catches_up_with_the_teacher(results, seed):
    r = results[seed]
    assert r["student_error_late"] <= 1.0 * r["teacher_error"]      # spec: ≤ 1.5 ×
    assert r["student_error_early"] >= 3.0 * r["student_error_late"]  # spec: clearly larger


@pytest.mark.slow
@pytest.mark.parametrize("seed", SEEDS)
def test_history_student_infers_the_wind(results, seed):
    assert results[seed]["wind_estimate_error"] <= 0.14 * 0.8      # spec: ≤ 20 % of the wind


@pytest.mark.slow
@pytest.mark.parametrize("seed", SEEDS)
def test_memoryless_student_cannot_hold_the_line(results, seed):
    r = results[seed]
    assert r["memoryless_error"] >= 3.0 * r["teacher_error"]         # spec: ≥ 2 ×
    assert r["memoryless_estimate_error"] >= 2 * r["wind_estimate_error"]


@pytest.mark.slow
@pytest.mark.parametrize("seed", SEEDS)
def test_dagger_distillation_beats_plain_bc(results, seed):
    """Cloned on the teacher's rollouts, the student reads the wind off the teacher's actions;
    driving itself, that cue is gone. DAgger trains it on its own histories."""
    r = results[seed]
    assert r["bc_student_error_late"] >= 3 * r["student_error_late"]


@pytest.mark.slow
@pytest.mark.parametrize("w", [-1.3, 1.1])
def test_student_adapts_to_other_winds(sim, w):
    r = sim.evaluate(wind=w, episodes=200, seed=5)
    assert r["student_error_late"] <= 1.0 * r["teacher_error"]
    assert r["wind_estimate_error"] <= 0.2 * abs(w)
    assert r["memoryless_error"] >= 2 * r["teacher_error"]


# ---- the student never sees the wind ------------------------------------------------------------

def test_student_policy_takes_only_the_history():
    params = list(inspect.signature(wind.Student.act).parameters)
    assert params == ["self", "history"]


def _inputs_by_step(sim, params, seed, change_at, new_wind, steps):
    """Run a live episode, changing the wind before step ``change_at``; record every array the
    robot's student is handed, and the actions the world executes (robot, ghost)."""
    seen, actions = [], []
    student = sim.students[params["student"]]
    real_act = student.act

    def spy(history):
        seen.append(np.array(history, copy=True))
        return real_act(history)

    student.act = spy
    try:
        sim.reset(params, seed)
        real_step = sim.world.step

        def step_spy(u, w):
            actions.append(np.array(u, copy=True))
            real_step(u, w)

        sim.world.step = step_spy
        for t in range(steps):
            if t == change_at:
                sim.set_params({"wind": new_wind})
            sim.step()
    finally:
        del student.act
    return seen, np.array(actions)


@pytest.mark.parametrize("student", ["history", "memoryless"])
def test_student_input_is_blind_to_the_current_wind(sim, student):
    """Two runs share seed and wind until step 60, where one run's wind flips. The student's
    input at step 60 must be identical in both: the new wind has not pushed the robot yet, so
    only a student handed the wind could tell. The teacher's ghost, told the wind, reacts at
    once — the check can see a difference when there is one."""
    params = {"wind": 0.8, "student": student}
    a, acts_a = _inputs_by_step(sim, params, 4, 60, 0.8, 64)
    b, acts_b = _inputs_by_step(sim, params, 4, 60, -1.2, 64)
    assert len(a) == len(b) == 64
    for t in range(61):
        np.testing.assert_array_equal(a[t], b[t])
    assert not np.array_equal(a[61], b[61])  # the flipped wind shows up a step later
    # the input is exactly the robot's sensed history: (1, K, 3), nothing more
    assert all(h.shape == (1, sim.cfg.history, 3) for h in a)
    np.testing.assert_array_equal(acts_a[:61, 0], acts_b[:61, 0])   # robot: blind at step 60
    np.testing.assert_array_equal(acts_a[:60, 1], acts_b[:60, 1])
    assert abs(acts_a[60, 1] - acts_b[60, 1]) > 1.5                   # ghost: told the wind


def test_evaluate_students_see_only_history(sim, monkeypatch):
    """In the vectorised evaluation too, students are handed (N, K, 3) histories only, and the
    first one does not depend on the episode's wind (it has not blown yet)."""
    real = wind.Student.act
    inputs = []

    def spy(self, history):
        inputs.append(np.array(history, copy=True))
        return real(self, history)

    monkeypatch.setattr(wind.Student, "act", spy)
    first = {}
    for w in (0.8, -1.4):
        inputs.clear()
        sim.evaluate(wind=w, episodes=20, seed=9)
        assert inputs and all(h.shape == (20, sim.cfg.history, 3) for h in inputs)
        first[w] = inputs[0]
    np.testing.assert_array_equal(first[0.8], first[-1.4])


# ---- live episode, determinism, schema ---------------------------------------------------------

def test_episode_runs_to_its_end_with_small_json_frames(sim):
    state = sim.reset({"wind": 0.8, "student": "history"}, 0)
    assert state["t"] == 0 and abs(state["estimate"]) < 0.5  # calm air so far
    n = 0
    while not sim.done:
        state = sim.step()
        n += 1
        assert len(json.dumps(state)) < 400
    assert n == sim.cfg.steps
    assert set(state) >= {"x", "ghost", "wind", "estimate", "t"}
    summary = sim.summary()
    json.dumps(summary)
    assert summary["student_error_late"] < summary["student_error_early"]
    assert sim.step() == state  # stepping past the end changes nothing
    json.dumps(sim.scene())


def test_moving_the_slider_changes_the_wind_live(sim):
    sim.reset({"wind": 0.8, "student": "history"}, 2)
    for _ in range(100):
        sim.step()
    assert abs(sim.state()["estimate"] - 0.8) < 0.3
    sim.set_params({"wind": -1.0})
    for _ in range(100):
        state = sim.step()
    assert state["wind"] == -1.0 and abs(state["estimate"] + 1.0) < 0.3


def test_evaluate_command_is_reproducible_and_json_ready(sim):
    a = sim.command("evaluate", {"episodes": 30, "seed": 3, "wind": 0.5})
    b = sim.command("evaluate", {"episodes": 30, "seed": 3, "wind": 0.5})
    assert a == b
    assert {"teacher_error", "student_error_early", "student_error_late",
            "wind_estimate_error", "memoryless_error"} <= set(a)
    json.dumps(a)
