"""Generalisation (issue 14): the paper's PTZ protocol as an evaluation (--eval-variant), domain randomisation
(live sim and replay-state augmentation, each part a flag), more persons with test-only faces, and the
shipped pretrained weights."""

from __future__ import annotations

import json
from argparse import Namespace

import numpy as np
import pytest
import torch
from netutil import free_port
from synthetic import centred_at, make_capture, small_ptz_grid

from facefind_common.envs import dataset as ds
from facefind_common.envs.augment import AugmentConfig, AugmentedObservations, Draw, augment
from facefind_common.envs.env import make_replay_env, make_sim_env
from facefind_common.rl import pretrained
from facefind_common.rl.pretrained import greedy, load_network, resolve_weights
from facefind_common.sim import randomise as rnd

TWO_VARIANTS = [{"person": 0, "variant": 0}, {"person": 0, "variant": 1}, {"person": 1, "variant": 1}]


@pytest.fixture
def two_variant_capture(tmp_path):
    return make_capture(tmp_path / "ptz-v.mcap", small_ptz_grid(), centred_at((4, 4), scale=0.05), scenes=TWO_VARIANTS)


# --- the paper's protocol: --eval-variant --------------------------------------------------------------------

def test_replay_env_selects_scenes_by_variant_and_names_what_is_missing(two_variant_capture):
    env = make_replay_env(two_variant_capture, persons=[0, 1], variants=[1])
    assert env.world.scenes == [{"person": 0, "variant": 1}, {"person": 1, "variant": 1}]
    assert make_replay_env(two_variant_capture, persons=[0]).world.n_scenes == 2  # any variant, as before
    with pytest.raises(ds.DatasetError, match="person 1 variant 0"):
        make_replay_env(two_variant_capture, persons=[0, 1], variants=[0])


def test_up_passes_eval_variant_to_the_evaluator_which_labels_its_results(two_variant_capture, tmp_path):
    from facefind_common.ops.up import UpConfig, commands
    from facefind_common.report import figures as report
    from facefind_common.runtime.actor import build_env, parse_args
    from facefind_common.transport import bus, wire
    from services.actor.evaluator import Evaluator

    argv = commands(UpConfig(rig="ptz", eval_persons="1", eval_variant="1"), tmp_path, two_variant_capture)["evaluator"]
    assert argv[argv.index("--eval-variant") + 1] == "1"
    _, args = parse_args(argv[argv.index("services.actor") + 1:])
    assert args.eval_variant == "1"
    env = build_env("ptz", "replay", str(two_variant_capture), "0", args.eval_variant)
    assert [s["variant"] for s in env.world.scenes] == [1]
    with bus.open_session("peer", listen=[f"tcp/127.0.0.1:{free_port()}"]) as session:
        ev = Evaluator(session, "ptz", env, episodes=5, persons="0", variants="1", component="evaluator-v1")
        try:
            ev.policy.load_file("pretrained:ptz")  # the evaluator's --weights path (shipped weights)
            msg = ev.evaluate_now()
        finally:
            ev.close()
    back = wire.decode(msg.encode(), expect=wire.EvalResult)
    assert (back.persons, back.variants) == ("0", "1")
    data = report.RunData(files=[], rig="ptz", t0=None, learner=[], actors={}, streams={"evaluator-v1": []},
                          episodes=[], segments=[], persons={"evaluator-v1": ("0", False)},
                          variants={"evaluator-v1": "1"})
    assert data.label("evaluator-v1") == "evaluator-v1 (persons 0) on variant 1"


def test_train_evaluates_on_the_other_variant_and_records_it(two_variant_capture, tmp_path):
    from facefind_common.rl import train

    args = Namespace(set=["learning_starts=60", "eval_every_updates=100", "progress_every_steps=100", "bf16=auto"],
                     total_env_steps=160, resume=None, run_dir=tmp_path / "run", persons="0", eval_persons=None,
                     env="replay", rig="ptz", dataset=two_variant_capture, variants="0", eval_variant="1",
                     eval_dataset=None, augment=AugmentConfig(brightness=10), init=None, randomise=None,
                     until_success=None)
    assert train.run(args) == 0
    config = json.loads((tmp_path / "run" / "config.json").read_text())
    env_desc = config["env"]
    from facefind_common.rl.dqn import native_bf16

    # bf16=auto is stored as null; what it resolved to on this machine is recorded beside it
    assert config["dqn"]["bf16"] is None
    assert config["precision"] == ("bf16" if native_bf16(torch.device("cpu")) else "fp32")
    assert (env_desc["variants"], env_desc["eval_variants"], env_desc["augment"]["brightness"]) == ([0], [1], 10)
    from facefind_common.report.figures import merge, read_file

    files = [read_file(p) for p in sorted((tmp_path / "run").glob("recording*.mcap"))]
    assert files, "train wrote no recording"
    data = merge(files)
    assert data.variants.get("train") == "1" and data.label("train") == "train (persons 0) on variant 1"


def test_train_validates_on_several_captures_and_their_persons(two_variant_capture, tmp_path):
    """--eval-dataset repeats (validation photos apart from the training ones); without --eval-persons the
    evaluation runs on every person those captures hold, and the evaluations say so."""
    from facefind_common.rl import train

    grid = small_ptz_grid()
    val = [make_capture(tmp_path / f"val{i}.mcap", grid, centred_at((2 + i, 5), scale=0.05),
                        scenes=[{"person": 500 + i, "variant": 0}]) for i in range(2)]
    args = Namespace(set=["learning_starts=60", "eval_every_updates=100", "progress_every_steps=100"],
                     total_env_steps=160, resume=None, run_dir=tmp_path / "run", persons=None, eval_persons=None,
                     env="replay", rig="ptz", dataset=[two_variant_capture], variants=None, eval_variant=None,
                     eval_dataset=val, augment=None, init=None, randomise=None, until_success=None)
    assert train.run(args) == 0
    env_desc = json.loads((tmp_path / "run" / "config.json").read_text())["env"]
    assert env_desc["persons"] == [0, 1] and env_desc["eval_persons"] == [500, 501]
    assert env_desc["eval_dataset"] == [str(v) for v in val]
    evals = [json.loads(line) for line in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()
             if '"eval' in line]
    assert evals, "no evaluation was logged"


# --- replay augmentation (rl/augment.py) -------------------------------------------------------------------

def _frames(n=4, value=100):
    rng = np.random.default_rng(0)
    return rng.integers(value - 40, value + 40, size=(n, 84, 84, 1), dtype=np.uint8)


def test_augment_off_is_identical_and_never_writes_its_input():
    x = _frames()
    before = x.copy()
    out = augment(x, AugmentConfig(), np.random.default_rng(1))
    assert np.array_equal(out, x) and out is not x
    augment(x, AugmentConfig(brightness=30, noise_std=5, shift_pad=4, blur_sigma=1, contrast=0.3),
            np.random.default_rng(1))
    assert np.array_equal(x, before)


def test_brightness_shifts_the_mean_by_the_set_amount():
    x = np.full((3, 84, 84, 1), 100, np.uint8)
    d = Draw(brightness=np.array([20.0, -15.0, 0.0]), contrast=np.ones(3), sigma=np.zeros(3),
             dx=np.zeros(3, int), dy=np.zeros(3, int))
    out = augment(x, AugmentConfig(brightness=20), np.random.default_rng(0), d)
    assert out.reshape(3, -1).mean(axis=1).tolist() == [120.0, 85.0, 100.0]


def test_noise_has_the_set_std():
    x = np.full((8, 84, 84, 1), 128, np.uint8)
    out = augment(x, AugmentConfig(noise_std=6.0), np.random.default_rng(0)).astype(float)
    assert abs(out.std() - 6.0) < 0.1 and abs(out.mean() - 128) < 0.1


def test_drq_shift_moves_content_by_the_pad():
    x = np.zeros((2, 1, 84, 84), np.uint8)  # channel-first works too
    x[:, 0, 40, 40] = 255
    d = Draw(brightness=np.zeros(2), contrast=np.ones(2), sigma=np.zeros(2), dx=np.array([4, -4]),
             dy=np.array([-4, 2]))
    out = augment(x, AugmentConfig(shift_pad=4), np.random.default_rng(0), d)
    assert np.argwhere(out[0, 0] == 255).tolist() == [[44, 36]]  # crop offset (dy, dx) moves content by (-dy, -dx)
    assert np.argwhere(out[1, 0] == 255).tolist() == [[38, 44]]
    rand = augment(x, AugmentConfig(shift_pad=4), np.random.default_rng(3))
    for img in rand[:, 0]:
        (r, c), = np.argwhere(img == 255)
        assert abs(r - 40) <= 4 and abs(c - 40) <= 4


def test_mirror_runs_the_mirror_image_scene_exactly(two_variant_capture):
    """augment mirror=1: every state flipped left-right and the pan actions swapped, step for step the same
    episode as the scene itself driven with the opposite pans; tilt actions stay; not for a grid without a
    symmetric pan axis."""
    from facefind_common.core.grid import Axis, PoseGrid
    from facefind_common.envs.augment import mirror_actions

    plain = make_replay_env(two_variant_capture, persons=[0], variants=[0])
    mirror = make_replay_env(two_variant_capture, persons=[0], variants=[0], augment=AugmentConfig(mirror=1.0))
    start = plain.unwrapped.grid.flat((3, 5))
    o_plain, _ = plain.reset(options={"start": start})
    o_mirror, info = mirror.reset(options={"start": start})
    assert info["mirrored"] and np.array_equal(o_mirror, np.flip(o_plain, axis=1))
    assert not np.array_equal(o_mirror, o_plain)
    twin = {4: 7, 5: 6, 6: 5, 7: 4}  # -4pi/75 <-> +4pi/75 pan, -pi/75 <-> +pi/75 pan
    for a in (6, 6, 2, 4, 1, 7):
        op, rp, tp, up, _ = plain.step(twin.get(a, a))
        om, rm, tm, um, _ = mirror.step(a)
        assert np.array_equal(om, np.flip(op, axis=1)) and (rm, tm, um) == (rp, tp, up)
        if tp or up:
            break
    assert mirror_actions(plain.unwrapped.grid) == [0, 1, 2, 3, 7, 6, 5, 4]
    lopsided = PoseGrid("ptz", (Axis("pan", -0.2, 0.05, 5, "rad"), Axis("tilt", -0.2, 0.05, 5, "rad")))
    with pytest.raises(ValueError, match="symmetric"):
        mirror_actions(lopsided)
    with pytest.raises(ValueError, match="ptz"):
        mirror_actions(PoseGrid("arm", (Axis("y", 0.0, 0.1, 3, "m"),)))
    with pytest.raises(ValueError, match="probability"):
        AugmentConfig(mirror=1.5)


def test_augmented_env_keeps_rewards_and_changes_observations(two_variant_capture):
    clean = make_replay_env(two_variant_capture, persons=[0], variants=[0])
    aug = make_replay_env(two_variant_capture, persons=[0], variants=[0], augment=AugmentConfig(brightness=40))
    assert isinstance(aug, AugmentedObservations)
    o1, _ = clean.reset(options={"start": 5})
    o2, _ = aug.reset(options={"start": 5})
    assert o1.shape == o2.shape and not np.array_equal(o1, o2)
    for a in (0, 1, 2):
        r1, r2 = clean.step(a)[1], aug.step(a)[1]
        assert r1 == r2
    assert make_replay_env(two_variant_capture, augment=AugmentConfig()).__class__.__name__ == "FaceFindEnv"


# --- live-sim domain randomisation (sim/randomise.py) ---------------------------------------------------------

def test_apply_image_off_is_identical_and_each_part_does_what_it_says():
    rgb = np.full((60, 80, 3), 100, np.uint8)
    assert rnd.apply_image(rgb, rnd.SceneDraw(), np.random.default_rng(0)) is rgb
    brighter = rnd.apply_image(rgb, rnd.SceneDraw(exposure=1.5), np.random.default_rng(0))
    assert abs(brighter.mean() - 150) < 0.6
    noisy = rnd.apply_image(rgb, rnd.SceneDraw(noise_std=5.0), np.random.default_rng(0)).astype(float)
    assert abs(noisy.std() - 5.0) < 0.2
    dark_gamma = rnd.apply_image(rgb, rnd.SceneDraw(gamma=1.5), np.random.default_rng(0))
    assert abs(dark_gamma.mean() - 255 * (100 / 255) ** 1.5) < 0.6
    edge = np.zeros((60, 80, 3), np.uint8)
    edge[:, 40:] = 200
    jpeg = rnd.apply_image(edge, rnd.SceneDraw(jpeg_quality=10), np.random.default_rng(0))
    assert jpeg.shape == edge.shape and not np.array_equal(jpeg, edge)


def test_randomisation_parses_validates_and_draws_within_its_ranges():
    cfg = rnd.Randomisation.parse("light_deg=20,exposure=0.5,jpeg_quality=40-90,camera_height=0.05")
    assert cfg.jpeg_quality == (40, 90) and cfg.active and cfg.changes_scene
    assert not rnd.Randomisation().active
    with pytest.raises(ValueError):
        rnd.Randomisation.parse("sunshine=3")
    rng = np.random.default_rng(0)
    for _ in range(20):
        d = rnd.scene_draw(cfg, rng)
        assert 40 <= d.jpeg_quality <= 90 and abs(d.camera_dz) <= 0.05 and 2 ** -0.5 <= d.exposure <= 2 ** 0.5


def test_live_randomisation_off_renders_identical_frames_and_on_changes_the_scene():
    kw = {"width": 160, "height": 100}
    plain = make_sim_env("ptz", (0,), **kw)
    off = make_sim_env("ptz", (0,), randomise=rnd.Randomisation(), **kw)
    on = make_sim_env("ptz", (0,), randomise=rnd.Randomisation(light_deg=40, wall_colour=0.3, exposure=0.7),
                      seed=3, **kw)
    try:
        face = plain.world.rig(0).face_pose()
        flat = plain.grid.flat(tuple(int(round((face[a.name] - a.start) / a.step)) for a in plain.grid.axes))
        s_plain, s_off = plain.world.observe(0, flat)[0], off.world.observe(0, flat)[0]
        assert np.array_equal(s_plain, s_off)
        on.world.new_episode()
        s_on = on.world.observe(0, flat)[0]
        assert not np.array_equal(s_on, s_plain)
        on.world.new_episode()  # a new episode draws a new scene
        assert not np.array_equal(on.world.observe(0, flat)[0], s_on)
    finally:
        for e in (plain, off, on):
            e.close()


# --- more persons; faces reserved for testing ------------------------------------------------------------------

def test_more_persons_leave_the_original_24_unchanged_and_reserve_test_faces():
    from facefind_common.sim import persons as P

    assert P.N_PERSONS > 80
    faces = [P.person_spec(i)["face"] for i in range(P.N_PERSONS)]
    assert len(set(faces)) == P.N_PERSONS  # one face per person
    assert faces[:24] == ["astronaut"] + [f"lfw:{k}" for k in P.LFW_FACES]
    heights = [P.person_spec(i)["height"] for i in range(24)]
    assert heights == [round(1.55 + 0.35 * ((i * 7) % 24) / 23, 3) for i in range(24)]
    P.check_training_persons(range(0, 60))
    with pytest.raises(ValueError, match="reserved for testing"):
        P.check_training_persons([3, P.TEST_ONLY_PERSONS[0]])


# --- shipped weights -------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def full_arm_capture(tmp_path_factory):
    """A synthetic capture on the real arm grid (21 x 5 x 65), for the arm weights' episode."""
    from facefind_common.core.grid import arm_grid

    return make_capture(tmp_path_factory.mktemp("armcap") / "arm-p0.mcap", arm_grid(), centred_at((10, 2, 32)))


@pytest.mark.parametrize("rig", ["ptz", "arm"])
def test_pretrained_weights_load_and_run_one_greedy_episode(rig, request):
    path = resolve_weights(f"pretrained:{rig}")
    assert path.is_file() and path.suffix == ".safetensors"
    card = path.with_suffix(".md").read_text()
    assert pretrained.sha256(path) in card  # the model card names the file it describes
    capture = request.getfixturevalue("small_ptz_capture" if rig == "ptz" else "full_arm_capture")
    env = make_replay_env(capture)
    act = greedy(load_network(f"pretrained:{rig}"))
    obs, info = env.reset(options={"start": int(env.start_ids("eval")[0])})
    for _ in range(env.max_steps):
        obs, _, term, trunc, info = env.step(int(act(obs[None])[0]))
        if term or trunc:
            break
    assert term or trunc
    with pytest.raises(FileNotFoundError, match="shipped"):
        resolve_weights("pretrained:nosuch")
    assert str(resolve_weights("some/run")) == "some/run"


def test_pretrained_weights_reach_actors_and_train_init():
    from facefind_common.envs.testenv import CorridorEnv
    from facefind_common.rl import train
    from facefind_common.rl.dqn import DQNConfig
    from facefind_common.rl.dqn import train as dqn_train
    from facefind_common.runtime.actor import Policy

    policy = Policy()
    policy.load_file("pretrained:ptz")
    init = train._init_weights("pretrained:ptz")
    assert all(torch.equal(policy.net.state_dict()[k], init[k].float()) for k in init)
    result = dqn_train(CorridorEnv(), DQNConfig(total_env_steps=20, learning_starts=1000), init=init)
    state = result.learner.online.state_dict()
    assert all(torch.equal(state[k], init[k].float()) for k in init)  # no updates yet: exactly the init


def test_actors_take_augment_and_randomise_flags(two_variant_capture):
    from facefind_common.runtime.actor import build_env, parse_args

    _, args = parse_args(["--rig", "ptz", "--augment", "brightness=10,shift_pad=2", "--randomise", "light_deg=20"])
    assert args.augment == AugmentConfig(brightness=10, shift_pad=2) and args.randomise.light_deg == 20
    env = build_env("ptz", "replay", str(two_variant_capture), "0", augment=args.augment)
    assert isinstance(env, AugmentedObservations)
    sim = build_env("ptz", "sim", None, "0", randomise=args.randomise)
    try:
        assert sim.unwrapped.world.randomise == args.randomise
    finally:
        sim.close()
    with pytest.raises(SystemExit):
        parse_args(["--augment", "sparkle=3"])
