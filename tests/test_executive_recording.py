"""The run recording (``keizoku run --record``, issue 6): what it holds, at what rates, in which frames.

One short mission in the textured room with every sensor on (so the runner adds localization and
the accumulated map), a target written into the world model as a stand-in for issue 7's
recognisers, the recording read back with Rerun's own reader. Ground truth is used only to score
where the recorded map's walls land (the room's true extent).
"""

from __future__ import annotations

import textwrap

import numpy as np
import pytest

from keizoku.executive import Runner
from keizoku.executive import recording as R
from keizoku.world_model.types import Target

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    d = tmp_path_factory.mktemp("recording")
    tree = d / "short_walk.yaml"
    tree.write_text(textwrap.dedent("""\
        schema: keizoku.mission/1
        name: short_walk
        scene: room
        root:
          type: fall_guard
          name: guarded
          child: {type: skill, skill: walk, name: go, params: {goal: [0.8, 0.0, 0.0]}}
        """))
    rrd = d / "run.rrd"
    runner = Runner(tree, seed=0, record=rrd)
    names = [e.name for e, _ in runner.estimators]
    assert names[:3] == ["thermal", "localization", "map"], names  # localization by default, before the map
    runner.world.write("targets", {"valve": Target("valve", "valve", np.array([3.0, 0.5, 1.1, 0.0, 0.0, 0.3]),
                                                   np.diag([0.01, 0.04, 0.0025, 0.01, 0.01, 0.01]), 0.0, 3)}, 0.0)
    summary = runner.run()
    assert summary.success, summary.failure_reason
    return runner, rrd, _read(rrd)


def _read(path) -> dict[str, list[tuple[float, dict]]]:
    """entity path -> [(sim time [s] or None if static, {component column: value})] in log order."""
    import rerun.chunk

    rows: dict[str, list] = {}
    for chunk in rerun.chunk.RrdReader(path).stream():
        rb = chunk.to_record_batch()
        names = rb.schema.names
        cols = {n: rb.column(n).to_pylist() for n in names if ":" in n}
        times = rb.column("sim_time").cast("int64").to_pylist() if "sim_time" in names else [None] * rb.num_rows
        for i in range(rb.num_rows):
            t = None if times[i] is None else times[i] * 1e-9
            rows.setdefault(chunk.entity_path, []).append((t, {n: v[i] for n, v in cols.items()}))
    for v in rows.values():
        v.sort(key=lambda r: -1.0 if r[0] is None else r[0])
    return rows


def _at(rows: list, t: float) -> dict:
    """The row in effect at time ``t`` (the newest logged at or before it)."""
    best = None
    for rt, r in rows:
        if rt is None or rt <= t + 1e-9:
            best = r
    assert best is not None
    return best


def _T(row: dict) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = np.asarray(row["Transform3D:mat3x3"][0], dtype=float).reshape(3, 3).T  # column-major
    T[:3, 3] = row["Transform3D:translation"][0]
    return T


def test_recording_holds_map_pose_sources_targets_and_the_rest(run):
    runner, _, rows = run
    need = ["world/odom", "world/gait", "world/gait/robot/base_link", "world/gait/footsteps/planned",
            "world/odom/map/cloud", "world/odom/map/heightmap", "world/pose", "world/pose/covariance",
            "world/pose_sources/pf_slam", "world/pose_sources/pf_slam/trajectory", "world/targets/valve",
            "world/targets/valve/frame", "world/target_covariance/valve", "tree/status", "thermal/left_knee"]
    need += [f"world/odom/pose_sources/{s}{t}" for s in ("gait", "vo", "pf") for t in ("", "/trajectory")]
    missing = [e for e in need if "/" + e not in rows]
    assert not missing, (missing, sorted(rows))


def test_recording_rates_are_modest(run):
    runner, rrd, rows = run
    T = runner.now
    cloud, hm = rows["/world/odom/map/cloud"], rows["/world/odom/map/heightmap"]
    # every MAP_PERIOD_S when the map changed, and once at the end
    assert 2 <= len(cloud) <= T / R.MAP_PERIOD_S + 2 and len(hm) == len(cloud)
    assert max(len(r["Points3D:positions"]) for _, r in cloud) <= R.MAX_CLOUD_POINTS
    assert len(rows["/world/pose"]) <= T / R.POSE_PERIOD_S + 2
    assert len(rows["/world/odom/pose_sources/gait/trajectory"]) <= T / R.TRAJECTORY_PERIOD_S + 2
    # the target is logged when the entry changes (the recognisers also write it), not every tick
    assert 1 <= len(rows["/world/targets/valve"]) <= T / R.POSE_PERIOD_S + 2


def test_recording_is_frame_consistent(run):
    runner, _, rows = run
    odom = rows["/world/odom"]
    # pf (odometry frame, under world/odom) and pf_slam (map frame) are the same estimate: the
    # logged odom transform in effect takes one onto the other
    checked = 0
    for t, r in rows["/world/pose_sources/pf_slam"][-10:]:
        pf = dict((rt, rr) for rt, rr in rows["/world/odom/pose_sources/pf"]).get(t)
        if pf is None:
            continue
        p_map = _T(_at(odom, t)) @ np.append(pf["Arrows3D:origins"][0], 1.0)
        np.testing.assert_allclose(p_map[:3], r["Arrows3D:origins"][0], atol=2e-3)
        checked += 1
    assert checked >= 5
    # the cloud, logged in the odometry frame, lands on the room's true walls in the map frame
    # (scoring only: the map frame is the gait frame at the start, the robot started at the origin)
    t_end, cloud = rows["/world/odom/map/cloud"][-1]
    pts = np.asarray(cloud["Points3D:positions"], dtype=float)
    pts = (_T(_at(odom, t_end)) @ np.c_[pts, np.ones(len(pts))].T).T[:, :3]
    p = runner.backend.scene.params
    x0, x1, y0, y1 = p["room_x0"], p["room_x1"], p["room_y0"], p["room_y1"]
    walls = pts[(pts[:, 2] > 0.3) & (pts[:, 2] < 2.5)]
    d = np.min(np.abs(np.stack([walls[:, 0] - x0, walls[:, 0] - x1, walls[:, 1] - y0, walls[:, 1] - y1])), axis=0)
    d = d[d < 0.5]
    assert d.size > 2000 and np.median(d) < 0.03
    # the heightmap's floor cells sit on the floor
    _, hm = rows["/world/odom/map/heightmap"][-1]
    z = np.asarray(hm["Points3D:positions"], dtype=float)[:, 2]
    assert np.median(z) == pytest.approx(0.0, abs=0.03)


def test_target_and_covariances_are_drawn_where_the_world_model_has_them(run):
    _, _, rows = run
    _, tgt = rows["/world/targets/valve"][0]
    T = _T(tgt)
    np.testing.assert_allclose(T[:3, 3], [3.0, 0.5, 1.1], atol=1e-6)
    assert np.arctan2(T[1, 0], T[0, 0]) == pytest.approx(0.3, abs=1e-6)
    _, cov = rows["/world/target_covariance/valve"][0]
    # 2-sigma half sizes of diag(0.01, 0.04, 0.0025) m^2
    np.testing.assert_allclose(sorted(cov["Ellipsoids3D:half_sizes"][0]), [0.1, 0.2, 0.4], rtol=1e-5)
    _, pose_cov = rows["/world/pose/covariance"][-1]
    half = np.asarray(pose_cov["Ellipsoids3D:half_sizes"][0])
    assert np.all(half > 0) and np.all(half < 0.2)  # a localized robot: centimetres, not metres


def test_hand_paths_are_recorded_when_planned(tmp_path, monkeypatch):
    """A plugin skill waving a hand (a base-frame palm path) on the flat floor, no sensors."""
    from pathlib import Path

    from keizoku.executive.plugins import PATH_ENV

    plugin = Path(__file__).resolve().parent / "plugins" / "keizoku_wave"
    monkeypatch.setenv(PATH_ENV, str(plugin))
    rrd = tmp_path / "wave.rrd"
    runner = Runner(plugin / "trees" / "wave.yaml", sensors=False, record=rrd)
    assert runner.run().success
    rows = _read(rrd)
    path = rows.get("/world/gait/robot/base_link/hand_paths/right")
    assert path, sorted(k for k in rows if "hand" in k)
    strips = [r["LineStrips3D:strips"][0] for _, r in path if r.get("LineStrips3D:strips")]
    assert strips and len(strips[0]) >= 3  # the palm's start and the wave's waypoints
    # logged when planned, not every tick
    assert len(path) <= 10
