"""The contract every sim keeps (sims/base.py), checked once for all of them: its manifest is
complete and valid, its episodes are seeded, its params and command arguments are validated
(all-or-nothing), its frames are small and validate against its declared ``State``, the env
never branches on the method's name, and a live step that repeats a vectorised function in
plain Python follows it exactly."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

import sims
from server import protocol as P
from sims.base import CommandError, ParamError, defaults
from sims.cache import source_modules

SIM_IDS = list(sims.SIMS)
#: steps driven per contract check (or to the episode's end); a gail step is a whole
#: adversarial round (≈ 0.3 s), so it takes fewer
STEPS = {"gail": 4}
DEFAULT_STEPS = 60
#: no frame of any sim may exceed this (JSON bytes); scenes are sent once and may be bigger
MAX_FRAME_BYTES = 16 * 1024
MAX_SCENE_BYTES = 256 * 1024
#: small evaluate arguments, so the contract stays quick (``evaluate`` figures are tested
#: in tests/sims with the full counts)
SMALL_EVALUATE = {"road": {"episodes": 20}, "bounds": {"episodes": 20, "max_horizon": 40},
                  "rock": {"episodes": 20}, "wind": {"episodes": 10}, "gail": {"rounds": 2},
                  "denoise": {"samples": 20}, "bench": {"episodes": 5}}


@pytest.fixture(params=SIM_IDS)
def sim(request, make_sim):
    return make_sim(request.param)


def drive(sim, params: dict, seed: int, steps: int | None = None) -> list[dict]:
    steps = steps or STEPS.get(sim.id, DEFAULT_STEPS)
    frames = [sim.reset(params, seed)]
    while len(frames) <= steps and not sim.done:
        frames.append(sim.step())
    return frames


# ---- the declaration ----------------------------------------------------------------------

@pytest.mark.parametrize("sim_id", SIM_IDS)
def test_the_manifest_is_complete_and_valid(sim_id):
    cls = sims.load(sim_id)
    manifest = P.SimManifest.model_validate(cls.manifest())
    assert manifest.id == sim_id and manifest.title and cls.State and cls.Scene
    assert list(manifest.commands)[0] == "evaluate"
    assert manifest.evaluate.label.startswith(("Run ", "Draw "))
    for name, spec in cls.commands.items():
        assert callable(getattr(cls, f"cmd_{name}", None)), f"{name} has no cmd_{name}"
        assert spec.label
    for p in cls.params.values():
        assert p.label, "every param is labelled"
        for choice in p.choices or ():
            assert choice in cls.labels, f"choice {choice!r} has no label"
    json.dumps(manifest.model_dump())


@pytest.mark.parametrize("sim_id", SIM_IDS)
def test_the_model_cache_key_covers_every_source_the_sim_declares(sim_id):
    cls = sims.load(sim_id)
    modules = source_modules(cls)
    assert modules[0] == cls.__module__ and set(cls.sources) <= set(modules)
    assert "sims.learn.nets" in modules


def test_the_cache_key_follows_only_the_learning_code_a_sim_imports():
    """Editing one learner retrains the sims that use it, not every sim."""
    road, bench, gail = (source_modules(sims.load(s)) for s in ("road", "bench", "gail"))
    assert {"sims.learn.bc", "sims.learn.dagger"} <= set(road)
    assert "sims.learn.ddpm" not in road and "sims.learn.gail" not in road
    assert {"sims.learn.ddpm", "sims.learn.gmm", "sims.learn.cvae"} <= set(bench)
    assert "sims.learn.gail" in gail and "sims.learn.ddpm" not in gail
    # reached through another learner: bc imports nets
    assert "sims.learn.nets" in road


def test_sibling_modules_are_declared_where_models_come_from_them():
    assert "sims.road" in sims.load("bounds").sources
    assert {"sims.bench_world", "sims.bench_policies"} <= set(sims.load("bench").sources)


# ---- episodes -----------------------------------------------------------------------------

def test_same_seed_same_frames_other_seed_other_frames(sim):
    a = drive(sim, {}, 5)
    summary = sim.summary()
    assert drive(sim, {}, 5) == a and sim.summary() == summary
    assert drive(sim, {}, 6) != a


def test_frames_and_scene_validate_against_the_declared_models(sim):
    for params in ({}, {k: p.choices[-1] for k, p in sim.params.items() if p.choices}):
        for frame in drive(sim, params, 1):
            sim.State.model_validate(frame)
            assert len(json.dumps(frame, allow_nan=False)) < MAX_FRAME_BYTES
    scene = sim.scene()
    sim.Scene.model_validate(scene)
    assert len(json.dumps(scene, allow_nan=False)) < MAX_SCENE_BYTES
    json.dumps(sim.summary(), allow_nan=False)


def test_init_does_not_start_an_episode_and_reset_uses_the_defaults(make_sim):
    for sim_id in SIM_IDS:
        cls = sims.load(sim_id)
        sim = make_sim(sim_id)
        assert sim.p == defaults(cls.params)
        sim.reset(None, 0)
        assert sim.p == defaults(cls.params)


def _bad_values(p):
    if p.type == "choice":
        return ["nope", 1, None]
    if p.type == "bool":
        return [1, "yes"]
    out = ["fast", True, math.nan, math.inf]
    if p.min is not None:
        out.append(p.min - 1)
    if p.max is not None:
        out.append(p.max + 1)
    if p.type == "int":
        out.append((p.min or 0) + 0.5)
    return out


def test_params_are_validated_all_or_nothing(sim):
    sim.reset({}, 0)
    before = dict(sim.p)
    for name, p in sim.params.items():
        for bad in _bad_values(p):
            with pytest.raises(ParamError):
                sim.reset({name: bad}, 0)
            with pytest.raises(ParamError):
                sim.set_params({name: bad})
            assert sim.p == before, (name, bad)
    with pytest.raises(ParamError, match="unknown parameter"):
        sim.set_params({"gravity": 1})
    with pytest.raises(ParamError):
        sim.reset("not a dict", 0)


def test_commands_validate_their_arguments(sim):
    sim.reset({}, 0)
    for name in ("evaluate", *sim.commands):
        with pytest.raises(CommandError):
            sim.command(name, {"no_such_argument": 1})
    with pytest.raises(CommandError, match="unknown command"):
        sim.command("fly", {})
    for name, p in sim.evaluation.args.items():
        for bad in _bad_values(p):
            with pytest.raises(CommandError):
                sim.command("evaluate", {name: bad})


def test_every_command_runs_with_its_defaults_and_answers_json(sim):
    sim.reset({}, 0)
    for name, spec in sim.commands.items():
        if spec.with_params and "episodes" in spec.args.model_fields:
            data = sim.command(name, SMALL_EVALUATE[sim.id])
        else:
            data = sim.command(name, {})
        json.dumps(data, allow_nan=False)
        if spec.returns_state:
            sim.State.model_validate(sim.state())


def test_evaluate_is_reproducible_json_and_independent_of_the_episode(sim, make_sim):
    args = SMALL_EVALUATE[sim.id]
    fresh = make_sim(sim.id)             # no episode started: evaluate needs none
    first = fresh.command("evaluate", args)
    drive(sim, {}, 3, steps=5)
    assert sim.command("evaluate", args) == first
    json.dumps(first, allow_nan=False)


# ---- the env never branches on the method's name -------------------------------------------

def _swap_attr(attr):
    def swap(sim, a, b):
        d = dict(getattr(sim, attr))
        d[a], d[b] = d[b], d[a]
        setattr(sim, attr, d)
    return swap


def _swap_bench(sim, a, b):
    methods = dict(sim.models["methods"])
    methods[a], methods[b] = methods[b], methods[a]
    sim.models = {**sim.models, "methods": methods}


#: sim → (the choice param that picks the learned policy, two of its values, how to swap them)
SWAPS = {
    "road": ("method", "bc", "dagger", _swap_attr("policies")),
    "rock": ("policy", "mean", "multimodal", _swap_attr("policies")),
    "wind": ("student", "history", "memoryless", _swap_attr("students")),
    "bench": ("method", "dagger", "diffusion", _swap_bench),
}


@pytest.mark.parametrize("sim_id", list(SWAPS))
def test_plugging_one_policy_in_under_the_others_name_drives_the_same(make_sim, sim_id):
    param, a, b = SWAPS[sim_id][:3]
    plain, swapped = make_sim(sim_id), make_sim(sim_id)
    SWAPS[sim_id][3](swapped, a, b)
    strip = lambda frames: [{k: v for k, v in f.items() if k != param} for f in frames]
    assert strip(drive(plain, {param: b}, 7, steps=400)) == strip(drive(swapped, {param: a}, 7, steps=400))


def test_every_sim_without_a_swap_has_no_policy_choice():
    """bounds drives both policies side by side, gail has one learner, denoise's choice is
    the sampling algorithm, not a learned policy."""
    assert set(SIM_IDS) - set(SWAPS) == {"bounds", "gail", "denoise"}


# ---- live steps that repeat a vectorised function -----------------------------------------

@pytest.mark.parametrize("seed, epsilon, method", [(0, 0.06, "bc"), (1, 0.2, "dagger"),
                                                   (2, 0.3, "bc"), (3, 0.0, "dagger")])
def test_roads_live_step_equals_the_vectorised_step(make_sim, seed, epsilon, method):
    """RoadSim.step is ``rollout``'s step for one car in plain Python: driving the vectorised
    functions (observation table, slip, expert, advance) with the episode's own noise gives
    the same car, step by step, to the end."""
    from sims import road
    sim = make_sim("road")
    sim.reset({"epsilon": epsilon, "method": method}, seed)
    policy = sim.policies[method]
    E = Psi = s = np.zeros(1, np.int64)
    mistakes = 0
    for u, pick in sim.noise:
        if sim.done:
            break
        live = sim.step()
        states = np.stack([E, Psi, s], axis=1)
        shift = np.array([1 + int(pick * (road.N_ACTIONS - 1))])
        executed = road.slip(policy(states), epsilon, np.array([u]), shift)
        mistakes += int(executed[0] != road.expert(states)[0])
        E, Psi, s = road.advance(E, Psi, s, executed)
        assert (live["steer"], live["mistakes"]) == (int(executed[0]) - 2, mistakes)
        assert (sim.E, sim.Psi, sim.s) == (int(E[0]), int(Psi[0]), int(s[0]))
        assert live["crashed"] == bool(abs(E[0]) > road.CFG.crash_width)
    assert sim.done


def _wind_reference(sim, params: dict, seed: int):
    """The live wind episode as the vectorised ``World`` drives it (robot and ghost as a batch
    of two, the students and the teacher called on arrays): its frame after every step."""
    from sims import wind
    noise = wind.make_noise(np.random.default_rng(seed), 1, sim.cfg)
    world = wind.World({k: np.repeat(a, 2, axis=0) for k, a in noise.items()}, sim.cfg)
    student, w = sim.students[params["student"]], params["wind"]
    assert np.array_equal(world.history[:1], sim.world.history)
    while world.t < sim.cfg.steps:
        u_robot, w_hat = student.act(world.history[:1])
        u_ghost = sim.teacher.act(world.history[1:, -1, :2], np.array([w]))
        world.step(np.concatenate([u_robot, u_ghost]), np.full(2, w))
        yield {"t": world.t, "x": wind.r4(world.x[0]), "ghost": wind.r4(world.x[1]),
               "wind": wind.r4(w), "estimate": wind.r4(w_hat[0]), "student": params["student"]}
    assert np.array_equal(world.history[:1], sim.world.history)


def _rock_reference(sim, params: dict, seed: int):
    """The live rock run as the vectorised ``Drive`` drives it: its frame after every step."""
    from sims import rock
    d = rock.Drive(sim.policies[params["policy"]], params["cars"], np.random.default_rng(seed),
                   sim.cfg)
    while not d.done:
        d.step()
        yield {"step": d.k, "y": np.round(d.y, 4).tolist(), "crashed": d.crashed.tolist(),
               "at": np.where(d.stopped_at >= 0, d.stopped_at, d.k).tolist(),
               "plan": np.round(d.planned_path(), 3).tolist(),
               "replanned": d.k % sim.cfg.execute == 0, "policy": params["policy"]}


LIVE_REFERENCES = {"wind": _wind_reference, "rock": _rock_reference}


@pytest.mark.parametrize("sim_id, params, seed", [
    ("wind", {"student": "history", "wind": 0.8}, 0),
    ("wind", {"student": "memoryless", "wind": -1.2}, 3),
    ("wind", {"student": "history", "wind": 1.5}, 7),
    ("rock", {"policy": "mean", "cars": 6}, 0),
    ("rock", {"policy": "multimodal", "cars": 12}, 3),
    ("rock", {"policy": "multimodal", "cars": 1}, 5),
])
def test_a_live_step_in_floats_equals_the_vectorised_step(make_sim, sim_id, params, seed):
    """The live episode of these sims steps one robot or a few cars in plain Python floats (a
    step must fit 200 sessions at 30 fps); driving the vectorised functions that ``evaluate``
    uses with the same seed gives the same frames, exactly, step by step to the end."""
    sim = make_sim(sim_id)
    sim.reset(params, seed)
    steps = 0
    for expected in LIVE_REFERENCES[sim_id](sim, params, seed):
        assert sim.step() == expected, f"step {steps + 1} differs"
        steps += 1
    assert sim.done and steps > 40
