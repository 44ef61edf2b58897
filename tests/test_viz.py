"""Rerun recordings read back with Rerun's own reader: datasets and the MuJoCo scene."""

import types
from collections import Counter

import gymnasium as gym
import pytest
from rerun.chunk import RrdReader

import tasks  # noqa: F401  (registers the ids)
from testbed.cli import main
from viz.recording import RunRecorder, camera_view

# Rerun reports a malformed archetype as a warning and drops it: here that fails the test.
pytestmark = pytest.mark.filterwarnings("error::rerun.error_utils.RerunWarning")


@pytest.fixture(autouse=True)
def _no_analytics(monkeypatch):
    monkeypatch.setenv("RERUN_ANALYTICS", "0")


def _rows(path) -> Counter:
    rows = Counter()
    for chunk in RrdReader(path).stream():
        rows[chunk.entity_path] += chunk.num_rows
    return rows


@pytest.mark.parametrize("mode, observation_path", [("state", "/real/observation/1"),
                                                     ("pixels", "/real/observation")])
def test_generate_writes_the_dataset_as_a_recording(tmp_path, capsys, mode, observation_path):
    rrd = tmp_path / "data.rrd"
    assert main(["generate", "testbed/MountainCar-v1", "--episodes", "2", "--max-steps", "15",
                 "--obs-mode", mode, "--out", str(tmp_path / "data"), "--rrd", str(rrd)]) == 0
    assert "2 episodes, 32 frames" in capsys.readouterr().out
    rows = _rows(rrd)
    assert rows[observation_path] == 32  # 2 episodes of 15 steps and 16 observations
    assert rows["/action/0"] == rows["/reward"] == 30
    assert rows["/info/position"] == 32


def test_a_recording_path_must_end_in_rrd(tmp_path, capsys):
    with pytest.raises(SystemExit):
        main(["generate", "testbed/MountainCar-v1", "--episodes", "1", "--out",
              str(tmp_path / "data"), "--rrd", str(tmp_path / "data.mp4")])
    assert "must end in .rrd" in capsys.readouterr().err
    assert not (tmp_path / "data").exists()
    (tmp_path / "plain").write_text("a file")
    with pytest.raises(SystemExit):  # refused before the dataset it would record
        main(["generate", "testbed/MountainCar-v1", "--episodes", "1", "--out",
              str(tmp_path / "data"), "--rrd", str(tmp_path / "plain" / "data.rrd")])
    assert "is a file, not a folder" in capsys.readouterr().err
    assert not (tmp_path / "data").exists()


def test_a_recording_replaces_an_earlier_one_only_when_it_is_finished(tmp_path):
    earlier = tmp_path / "s.rrd"
    earlier.write_bytes(b"an earlier recording")
    recorder = RunRecorder(types.SimpleNamespace(is_image=False), ["a"], path=earlier)
    recorder.begin_episode(0)
    assert earlier.read_bytes() == b"an earlier recording"  # still there while it records
    assert (tmp_path / "s.partial.rrd").is_file()
    recorder.close()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s.rrd"]
    assert earlier.read_bytes()[:4] == b"RRF2"  # Rerun's own file now


def _record_scene(tmp_path, env_id: str, seeds, obs_mode: str = "state") -> Counter:
    env = gym.make(env_id, obs_mode=obs_mode)
    recorder = RunRecorder(types.SimpleNamespace(is_image=False), ["a"], path=tmp_path / "s.rrd")
    physics = env.unwrapped.physics
    for episode, seed in enumerate(seeds):
        observation, _ = env.reset(seed=seed)
        recorder.begin_episode(episode)
        for _ in range(3):
            recorder.log_scene(physics.model, physics.data, **camera_view(env, observation))
            recorder.step += 1
            observation, *_ = env.step(env.action_space.sample())
    recorder.close()
    env.close()
    return _rows(tmp_path / "s.rrd")


def test_scene_geometry_is_logged_again_when_a_reset_rewrites_it(tmp_path):
    rows = _record_scene(tmp_path, "testbed/Racing-v0", seeds=[0, 1, 1])
    # a new track rewrites the road mesh: logged at episodes 0 and 1, not again for the same
    # track; the car's own shape never changes, its pose is logged every step
    road = [path for path in rows if path.startswith("/scene/geoms/road_light")]
    assert road and rows[road[0]] == 2 * 2  # the shape and the world pose, twice
    chassis = next(path for path in rows if path.startswith("/scene/geoms/car_body"))
    assert rows[chassis] == 1 + 9


def test_scene_clears_geoms_a_reset_hides(tmp_path):
    _record_scene(tmp_path, "testbed/Warehouse-v0", seeds=[0, 1, 2, 3])
    # layouts of different sizes hide and show rack modules and clutter: a geom drawn in one
    # layout is cleared at the reset of a layout without it, at that episode's first step
    cleared, shown = {}, {}
    for chunk in RrdReader(tmp_path / "s.rrd").stream():
        if not chunk.entity_path.startswith("/scene/geoms/"):
            continue
        batch = chunk.to_record_batch()
        steps = batch.column("step").to_pylist()
        kind = cleared if "Clear:is_recursive" in batch.schema.names else shown
        kind.setdefault(chunk.entity_path, []).extend(steps)
    assert cleared, "no geom was cleared although the layouts differ"
    assert all(path.startswith(("/scene/geoms/rack", "/scene/geoms/clutter")) for path in cleared)
    assert any(path.startswith("/scene/geoms/rack") for path in cleared)
    assert all(step % 3 == 0 for steps in cleared.values() for step in steps)  # at a reset
    assert all(min(shown[path]) < min(steps) for path, steps in cleared.items())


def test_bench_measures_what_recording_costs():
    from testbed import bench

    rows = {row["name"]: row for row in bench.recording_rows(1, "cpu", steps=3, pixel_steps=12)}
    name = "run, mountain car K=30 D=3 N=100"
    plain, logged = rows[f"{name}, no recording"]["median"], rows[f"{name}, --rrd"]["median"]
    assert rows[f"{name}, --rrd overhead"]["median"] == pytest.approx((logged / plain - 1) * 100)
    assert 0 < rows["recording, 12-step racing pixel run 64x64"]["median"] < 5  # MB


def test_the_observation_camera_is_a_frustum_holding_what_it_saw(tmp_path):
    rows = _record_scene(tmp_path, "testbed/Warehouse-v0", seeds=[0, 1], obs_mode="pixels")
    # per step one pose and one image, once a pinhole
    assert rows["/scene/cameras/robot_eye"] == 6 + 6 + 1
    pinholes = [chunk for chunk in RrdReader(tmp_path / "s.rrd").stream()
                if chunk.entity_path == "/scene/cameras/robot_eye"
                and any("Pinhole" in str(c) for c in chunk.to_record_batch().schema.names)]
    assert pinholes


def test_videos_plots_checkpoints_and_preferences_are_readable_as_plain_files_would_be(tmp_path):
    import numpy as np
    import torch

    from training.agent import save_preference
    from training.model import Gaussian
    from training.trainer import save_checkpoint
    from viz.plots import training_curves
    from viz.video import write_video

    plain = tmp_path / "plain"
    plain.write_text("x")
    (tmp_path / "metrics.jsonl").write_text(
        '{"step": 1, "loss": 2.0, "kl": 1.0, "nll": 1.0, "grad_norm": 1.0}\n')
    written = [write_video([np.zeros((8, 8, 3), np.uint8)] * 2, tmp_path / "a.gif", fps=5),
               training_curves(tmp_path / "metrics.jsonl", tmp_path / "curves.png")]
    save_checkpoint(tmp_path / "checkpoint.pt", {"step": 1})
    save_preference(tmp_path / "preference.json", Gaussian(torch.zeros(2), torch.ones(2)))
    written += [tmp_path / "checkpoint.pt", tmp_path / "preference.json"]
    mode = plain.stat().st_mode & 0o777
    assert {path.name: oct(path.stat().st_mode & 0o777) for path in written} == \
        {path.name: oct(mode) for path in written}
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(
        ["plain", "metrics.jsonl", *(p.name for p in written)])  # no temporary left


def test_an_odd_sized_mp4_is_encoded_and_a_failed_encode_keeps_the_earlier_video(tmp_path,
                                                                                  monkeypatch):
    import imageio.v3 as iio
    import numpy as np

    from viz import video

    path = tmp_path / "a.mp4"
    frames = [np.full((9, 11, 3), 200, np.uint8)] * 3  # libx264's yuv420p refuses odd sizes
    video.write_video(frames, path, fps=5)
    assert iio.imread(path).shape == (3, 10, 12, 3)  # the last row and column repeated
    earlier = path.read_bytes()
    monkeypatch.setattr(video.iio, "imwrite", lambda *args, **kwargs: None)  # writes nothing
    with pytest.raises(ValueError, match="wrote nothing"):
        video.write_video(frames, path, fps=5)
    assert path.read_bytes() == earlier


def test_scene_colours_are_the_ones_mujoco_draws_materials_and_randomised_rgba_alike():
    import mujoco
    import numpy as np

    from viz.scene import DEFAULT_GEOM_RGBA, geom_colour

    env = gym.make("testbed/Warehouse-v0", obs_mode="state")
    env.reset(seed=0)
    physics = env.unwrapped.physics
    model, data = physics.model, physics.data
    scene = mujoco.MjvScene(model, maxgeom=10_000)
    mujoco.mjv_updateScene(model, data, mujoco.MjvOption(), None, mujoco.MjvCamera(),
                           mujoco.mjtCatBit.mjCAT_ALL, scene)
    drawn = {int(g.objid): g.rgba for g in scene.geoms[:scene.ngeom]
             if g.objtype == mujoco.mjtObj.mjOBJ_GEOM}
    with_material = [g for g in drawn if model.geom_matid[g] >= 0]
    recoloured = [g for g in with_material
                  if not np.array_equal(model.geom_rgba[g], DEFAULT_GEOM_RGBA)]
    assert recoloured and len(with_material) > len(recoloured)  # both kinds are checked
    for geom, rgba in drawn.items():
        expected = (np.clip(rgba, 0, 1) * 255).astype(np.uint8)
        assert np.array_equal(geom_colour(model, geom), expected), model.geom(geom).name
    env.close()


def test_the_blueprint_gives_each_policys_imagined_picture_a_view_of_its_own():
    from viz.recording import blueprint

    def views(container):
        for item in container.contents:
            yield from views(item) if hasattr(item, "kind") else [item]

    layout = blueprint(True, ["forward", "left"])
    origins = {str(view.origin) for view in views(layout.root_container)}
    assert {"plan/imagined/forward", "plan/imagined/left"} <= origins
    assert "plan/imagined" not in origins  # one 2D view stacked the pictures on one another
    vector = {str(view.origin) for view in views(blueprint(False, ["left"]).root_container)}
    assert not any(origin.startswith("plan/imagined") for origin in vector)


def test_a_geom_whose_material_is_transparent_is_not_logged_and_a_recoloured_one_is_again():
    import mujoco

    from viz.scene import log_geometry

    model = mujoco.MjModel.from_xml_string("""<mujoco><asset>
        <material name="glass" rgba="1 1 1 0"/><material name="red" rgba="1 0 0 1"/></asset>
        <worldbody><geom name="pane" type="box" size="1 1 1" material="glass"/>
        <geom name="crate" type="box" size="1 1 1" material="red"/></worldbody></mujoco>""")
    logged = []
    stream = types.SimpleNamespace(log=lambda path, *args, **kwargs: logged.append(path))
    signatures = {}
    drawn = log_geometry(stream, model, signatures)
    assert [path for _, path in drawn] == ["scene/geoms/crate"]  # MuJoCo draws no pane
    logged.clear()
    model.mat_rgba[model.geom_matid[1]] = [0, 0, 1, 1]  # the crate's material turns blue
    log_geometry(stream, model, signatures)
    assert "scene/geoms/crate" in logged


@pytest.mark.parametrize("depth", [1, 6])
def test_decision_bars_stay_readable_for_a_deep_tree(tmp_path, monkeypatch, depth):
    import imageio.v3 as iio
    import torch

    import viz.plots
    from training.plan_report import leaf_summaries
    from training.planner import Plan

    generator = torch.Generator().manual_seed(0)
    levels = [{key: torch.rand(2 ** (level + 1), 3, generator=generator)
               for key in ("risk", "ambiguity", "G")} for level in range(depth)]
    plan = Plan(torch.zeros(2), 0, levels, rho=0.1, gamma=1.0)
    bold, save = [], viz.plots._save

    def save_noting_bold_names(figure, path):
        ticks = [*figure.axes[0].get_xticklabels(), *figure.axes[0].get_yticklabels()]
        bold.extend(tick.get_text() for tick in ticks if tick.get_fontweight() == "bold")
        return save(figure, path)

    monkeypatch.setattr(viz.plots, "_save", save_noting_bold_names)
    out = viz.plots.policy_bars(plan, ["left", "right"], tmp_path / "bars.png")
    leaves = leaf_summaries(plan, ["left", "right"])
    assert bold == [min(leaves, key=lambda leaf: leaf[1] + leaf[2])[0]]
    height, width, _ = iio.imread(out).shape
    if depth == 1:  # two policies side by side, as figures 6 and 7
        assert width > height
    else:  # 64 policies a row each, not a strip thousands of pixels wide
        assert height > width and width < 1000 and height > 64 * 20
