"""Scenes (keizoku.sim.scenes): compile, determinism, door latch, valve, box and checkerboard."""

from __future__ import annotations

import math
import os
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import cv2  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

import keizoku  # noqa: E402
from keizoku.sim.scenes import (  # noqa: E402
    BOX_CHECKERBOARD,
    BOX_MASS,
    BOX_SIZE,
    DEFAULT_SCENE,
    SCENES,
    SceneInfo,
    UnknownSceneError,
    build_scene,
    door_angle,
    scene_names,
    valve_turns,
)

URDF = Path(keizoku.__file__).resolve().parent / "robot" / "jaxon_like.urdf"
DT = 0.001  # the backend's physics rate


def robot_spec(collide: bool = True) -> mujoco.MjSpec:
    """The robot as the backend hands it to a scene builder (stand-in for the lead's builder)."""
    spec = mujoco.MjSpec.from_file(str(URDF))
    spec.body("base_link").add_freejoint()
    for g in spec.geoms:
        g.contype, g.conaffinity = (2, 1) if collide else (0, 0)
    spec.option.timestep = DT
    return spec


def build(name: str, seed: int = 0, collide: bool = True, cameras=()):
    spec = robot_spec(collide)
    info = build_scene(name, spec, np.random.default_rng(seed))
    for cam in cameras:
        cam(spec, info)
    model = spec.compile()
    return spec, info, model


def add_look_camera(spec, name, pos, target, fovy=45.0, body=None):
    pos = np.asarray(pos, float)
    fwd = np.asarray(target, float) - pos
    fwd /= np.linalg.norm(fwd)
    right = np.cross(fwd, [0.0, 0.0, 1.0])
    if np.linalg.norm(right) < 1e-6:
        right = np.array([1.0, 0.0, 0.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, fwd)
    cam = (body or spec.worldbody).add_camera(name=name, pos=list(pos), fovy=fovy)
    cam.alt.type = mujoco.mjtOrientation.mjORIENTATION_XYAXES
    cam.alt.xyaxes = list(right) + list(up)
    return cam


def step(model, data, info: SceneInfo, seconds: float, applied: dict[int, float]):
    for _ in range(int(round(seconds / model.opt.timestep))):
        for mech in info.mechanisms:
            mech(model, data)
        data.qfrc_applied[:] = 0.0
        for dof, tau in applied.items():
            data.qfrc_applied[dof] = tau
        mujoco.mj_step(model, data)


def render(model, data, camera, height=320, width=640):
    with mujoco.Renderer(model, height, width) as r:
        r.update_scene(data, camera=camera)
        r.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = False
        return r.render().copy()


def model_arrays(model: mujoco.MjModel) -> dict[str, bytes]:
    out = {}
    for name in dir(model):
        if name.startswith("_"):
            continue
        try:
            value = getattr(model, name)
        except Exception:  # noqa: BLE001 - some attributes are not readable: skip
            continue
        if isinstance(value, np.ndarray):
            out[name] = value.tobytes()
    return out


def _box_cameras(spec, info):
    """Cameras in front of the box's board faces (1, 1.5, 2, 3 m) and above its top board."""
    p = info.params
    c, s = math.cos(p["box_yaw"]), math.sin(p["box_yaw"])
    face = np.array([p["box_x"], p["box_y"], p["table_height"] + BOX_SIZE[2] / 2])
    front = face + BOX_SIZE[1] / 2 * np.array([s, -c, 0.0])  # box -y face centre
    normal = np.array([s, -c, 0.0])
    for d in (1.0, 1.5, 2.0, 3.0):
        add_look_camera(spec, f"box_front_{d:.1f}", front + d * normal, front)
    top = face + np.array([0.0, 0.0, BOX_SIZE[2] / 2])
    add_look_camera(spec, "box_top_1.5", top + np.array([0.0, -0.3, 1.5]), top)
    # from the robot's approach: head height, 1.5 m in front, looking down at the box
    add_look_camera(spec, "box_approach", front + 1.5 * normal + np.array([0, 0, 0.85]), front)


def _head_camera(spec, info):
    # the head camera frame is REP-103 (x along the optical axis); MuJoCo cameras look along -z
    cam = spec.body("head_camera").add_camera(name="head", fovy=45.0)
    cam.alt.type = mujoco.mjtOrientation.mjORIENTATION_XYAXES
    cam.alt.xyaxes = [0, -1, 0, 0, 0, 1]


SURVEY = [(yaw, -10.0) for yaw in range(0, 360, 45)] + [(0.0, 60.0), (90.0, -60.0)]


def _survey_cameras(*spots):
    """Cameras at ``spots`` (x, y) 1.6 m high, looking around, up and down."""
    def add(spec, info):
        for k, (x, y) in enumerate(spots):
            for yaw, pitch in SURVEY:
                yr, pr = math.radians(yaw), math.radians(pitch)
                d = np.array([math.cos(yr) * math.cos(pr), math.sin(yr) * math.cos(pr),
                              math.sin(pr)])
                add_look_camera(spec, f"survey_{k}_{yaw:.0f}_{pitch:.0f}", (x, y, 1.6),
                                np.array([x, y, 1.6]) + d)
    return add


@pytest.fixture(scope="module")
def drc():
    return build(DEFAULT_SCENE, seed=0,
                 cameras=(_box_cameras, _head_camera, _survey_cameras((0.0, 0.0), (9.0, -1.0))))


# ------------------------------------------------------------------------------------------
def _check_names(model, info):
    kinds = {
        "door_hinge": "joint", "door_handle": "joint", "valve": "joint", "box_joint": "joint",
        "door": "body", "door_lever": "body", "valve_body": "body", "box": "body",
        "door_latch": "equality",
    }
    for role, name in info.objects.items():
        getattr(model, kinds.get(role, "geom"))(name)  # raises KeyError when missing
    for body, sites in info.graspables.items():
        bid = model.body(body).id
        assert sites
        for s in sites:
            assert model.site_bodyid[model.site(s).id] == bid


@pytest.mark.parametrize("name", scene_names())
def test_every_scene_compiles_and_steps(name):
    spec, info, model = build(name, seed=1)
    assert info.name == name and isinstance(info.description, str) and info.description
    assert len(info.robot_start) == 3
    assert model.vis.global_.offwidth >= 640 and model.vis.global_.offheight >= 480
    assert model.ntex >= 1, "the floor at least is textured"
    assert all(not model.light_castshadow[i] for i in range(model.nlight))
    _check_names(model, info)
    floor = model.geom("floor").id
    assert model.geom_friction[floor, 0] == 1.0
    world = [g for g in range(model.ngeom) if model.body_rootid[model.geom_bodyid[g]] !=
             model.body("base_link").id]
    assert all(model.geom_contype[g] == 1 and model.geom_conaffinity[g] == 3 for g in world)
    data = mujoco.MjData(model)
    step(model, data, info, 0.05, {})
    assert np.all(np.isfinite(data.qpos))


def test_unknown_scene_lists_the_known_ones():
    with pytest.raises(UnknownSceneError) as e:
        build_scene("moon", robot_spec(), np.random.default_rng(0))
    msg = str(e.value)
    assert isinstance(e.value, ValueError)
    assert "\n" not in msg and "moon" in msg
    assert all(n in msg for n in SCENES)
    assert scene_names() == list(SCENES) and DEFAULT_SCENE in SCENES


def test_same_seed_same_model_other_seed_differs():
    a = model_arrays(build(DEFAULT_SCENE, seed=7)[2])
    b = model_arrays(build(DEFAULT_SCENE, seed=7)[2])
    c = model_arrays(build(DEFAULT_SCENE, seed=8)[2])
    assert a.keys() == b.keys()
    assert [k for k in a if a[k] != b[k]] == []
    differ = {k for k in a if a[k] != c[k]}
    assert {"geom_pos", "tex_data"} <= differ


# ------------------------------------------------------------------------------------------
def _door_model(seed=3):
    spec, info, model = build("door", seed=seed, collide=False)
    hinge = model.joint(info.objects["door_hinge"])
    handle = model.joint(info.objects["door_handle"])
    return info, model, int(hinge.dofadr[0]), int(handle.dofadr[0]), int(handle.qposadr[0])


def test_latch_holds_the_door_until_the_handle_turns():
    info, model, door, handle, qh = _door_model()
    latch = info.params["door_latch_angle"]
    assert math.radians(35) <= latch <= math.radians(45)
    eq = model.equality(info.objects["door_latch"]).id
    assert model.eq_type[eq] == mujoco.mjtEq.mjEQ_JOINT and not model.eq_active0[eq]

    data = mujoco.MjData(model)  # handle at rest, push the door
    step(model, data, info, 1.0, {door: 30.0})
    assert math.degrees(door_angle(model, data, info)) < 2.0
    assert data.eq_active[eq]

    data = mujoco.MjData(model)  # handle held halfway to the latch angle: still latched
    k = model.jnt_stiffness[model.joint(info.objects["door_handle"]).id]
    step(model, data, info, 1.0, {handle: k * (0.5 * latch + 0.3), door: 30.0})
    assert data.qpos[qh] < latch
    assert math.degrees(door_angle(model, data, info)) < 2.0

    data = mujoco.MjData(model)  # handle held past the latch angle (to its stop): it opens
    step(model, data, info, 0.5, {handle: 4.0})
    assert data.qpos[qh] > latch
    step(model, data, info, 1.0, {handle: 4.0, door: 30.0})
    assert math.degrees(door_angle(model, data, info)) > 10.0
    assert not data.eq_active[eq]
    # released handle springs back; the open door is not caught by the latch
    step(model, data, info, 1.0, {door: 5.0})
    assert data.qpos[qh] < math.radians(5)
    assert math.degrees(door_angle(model, data, info)) > 10.0


def test_valve_counts_turns_and_has_friction():
    spec, info, model = build("valve", seed=2, collide=False)
    dof = int(model.joint(info.objects["valve"]).dofadr[0])
    assert 1.0 <= info.params["valve_height"] <= 1.2
    fl = model.dof_frictionloss[dof]
    assert fl > 1.0
    data = mujoco.MjData(model)
    step(model, data, info, 1.0, {dof: 0.3 * fl})  # below the friction: does not turn
    assert abs(valve_turns(model, data, info)) < 0.005
    step(model, data, info, 2.0, {dof: 3.0 * fl})
    t1 = valve_turns(model, data, info)
    assert t1 > 1.0
    step(model, data, info, 1.0, {dof: -3.0 * fl})
    assert valve_turns(model, data, info) < t1
    wheel = model.body(info.objects["valve_body"]).id
    rim = [g for g in range(model.ngeom) if model.geom_bodyid[g] == wheel
           and model.geom(g).name.startswith("valve_rim")]
    r = np.linalg.norm(model.geom_pos[rim][:, :2], axis=1)
    assert np.allclose(2 * r.mean(), 0.4, atol=0.03)  # 0.4 m ring
    assert len(info.graspables[info.objects["valve_body"]]) == 12  # every 30 deg


def test_box_mass_size_and_rest_on_the_table(drc):
    spec, info, model = drc
    box = model.body(info.objects["box"]).id
    assert model.body_mass[box] == pytest.approx(BOX_MASS, abs=1e-9)
    assert BOX_MASS == pytest.approx(4.0, abs=0.5)
    g = model.geom(info.objects["box_geom"]).id
    assert np.allclose(2 * model.geom_size[g], BOX_SIZE)
    assert BOX_SIZE == (0.450, 0.320, 0.350)
    tex = model.mat_texid[model.geom_matid[g]][mujoco.mjtTextureRole.mjTEXROLE_RGB]
    assert model.tex_type[tex] == mujoco.mjtTexture.mjTEXTURE_CUBE
    data = mujoco.MjData(model)
    data.qpos[:3] = (-2.0, 0.0, 1.2)  # robot out of the way, in the start area
    step(model, data, info, 0.5, {})
    z = data.xpos[box][2]
    assert z == pytest.approx(info.params["table_height"] + BOX_SIZE[2] / 2, abs=0.005)
    assert len(info.graspables["box"]) == 2


def test_grasp_sites_sit_on_their_object_facing_it(drc):
    """Each site's z axis (palm normal) points into its body from just outside the surface."""
    _, info, model = drc
    data = mujoco.MjData(model)
    data.qpos[2] = -10.0  # robot out of the way
    mujoco.mj_forward(model, data)
    geomid = np.zeros(1, np.int32)
    n = 0
    for body, sites in info.graspables.items():
        bid = model.body(body).id
        for s in sites:
            sid = model.site(s).id
            z = data.site_xmat[sid].reshape(3, 3)[:, 2]
            start = data.site_xpos[sid] - 0.05 * z
            dist = mujoco.mj_ray(model, data, start, z, None, 1, -1, geomid)
            assert geomid[0] >= 0 and model.geom_bodyid[geomid[0]] == bid, s
            assert dist == pytest.approx(0.05, abs=0.004), s
            n += 1
    assert n == 2 + 2 + 12


# ------------------------------------------------------------------------------------------
def _project(model, data, cam, pts, height=320, width=640):
    R = data.cam_xmat[cam].reshape(3, 3)
    pc = (np.asarray(pts) - data.cam_xpos[cam]) @ R  # camera frame: x right, y up, -z forward
    f = 0.5 * height / math.tan(math.radians(model.cam_fovy[cam]) / 2)
    u = width / 2 + f * pc[:, 0] / -pc[:, 2] - 0.5
    v = height / 2 - f * pc[:, 1] / -pc[:, 2] - 0.5
    return np.column_stack([u, v])


@pytest.mark.parametrize("camera,face", [
    ("box_front_1.0", "front"), ("box_front_1.5", "front"), ("box_front_2.0", "front"),
    ("box_front_3.0", "front"), ("box_top_1.5", "top"), ("box_approach", "front"),
])
def test_box_checkerboard_is_detected_where_declared(drc, camera, face):
    _, info, model = drc
    board = info.checkerboard
    assert board is BOX_CHECKERBOARD
    assert (board.inner_cols, board.inner_rows, board.square) == (6, 4, 0.05)
    data = mujoco.MjData(model)
    data.qpos[2] = -10.0
    mujoco.mj_forward(model, data)
    img = render(model, data, camera)
    gray = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)
    found, corners = cv2.findChessboardCorners(
        gray, (board.inner_cols, board.inner_rows),
        flags=cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE)
    assert found, f"no checkerboard seen by {camera}"
    # the detected corners are where the declared board frame says (up to OpenCV's order)
    box = model.body(info.objects["box"]).id
    pts = board.corners_box(face) @ data.xmat[box].reshape(3, 3).T + data.xpos[box]
    proj = _project(model, data, model.camera(camera).id, pts)
    det = corners.reshape(-1, 2)
    err = np.linalg.norm(det[:, None, :] - proj[None, :, :], axis=2).min(axis=1)
    assert err.max() < 1.5, err.max()


@pytest.mark.parametrize("name", ["room", "step", "door", "valve", DEFAULT_SCENE])
def test_indoor_scenes_leave_no_empty_pixel(name, drc):
    """Cameras see walls, floor or ceiling everywhere (segmentation: no background pixel)."""
    if name == DEFAULT_SCENE:
        _, info, model = drc
    else:
        _, info, model = build(name, seed=4, cameras=(_survey_cameras((0.0, 0.0)),))
    data = mujoco.MjData(model)
    data.qpos[2] = -10.0
    mujoco.mj_forward(model, data)
    cams = [i for i in range(model.ncam) if model.camera(i).name.startswith("survey_")]
    assert cams
    with mujoco.Renderer(model, 120, 240) as r:
        r.enable_segmentation_rendering()
        for cam in cams:
            r.update_scene(data, camera=cam)
            seg = r.render()
            assert (seg[..., 0] >= 0).all(), model.camera(cam).name


def test_default_scene_holds_the_mission_in_order(drc):
    _, info, model = drc
    p = info.params
    for role in ("door_hinge", "door_handle", "table", "box", "step", "valve"):
        assert role in info.objects
    assert info.robot_start == (0.0, 0.0, 0.0)
    door_x, table_x, box_x = p["door_x"], p["table_x"], p["box_x"]
    assert 1.8 <= door_x <= 2.2
    assert door_x + 1.0 < table_x and abs(box_x - table_x) < 0.1
    assert table_x + 1.0 < p["step_x"] < p["valve_x"] - 2.0
    assert 0.10 <= p["step_height"] <= 0.15 and 0.7 <= p["table_height"] <= 0.8
    # the walking corridor |y| < 0.6 is clear except for the step (and the door itself)
    data = mujoco.MjData(model)
    data.qpos[2] = -10.0
    mujoco.mj_forward(model, data)
    for g in range(model.ngeom):
        name = model.geom(g).name
        if not (name.startswith("obstacle") or name.startswith("table")):
            continue
        r = float(np.max(model.geom_size[g][:2])) * math.sqrt(2)
        assert abs(data.geom_xpos[g][1]) - r > 0.6, name
    assert abs(p["step_y"]) < 0.2 and abs(p["door_y"]) < 0.2 and abs(p["valve_y"]) < 0.2


def test_render_time_head_camera(drc):
    """Not asserted: print the cost of one 640x320 RGB frame of drc_indoor from the head."""
    _, info, model = drc
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    data.qpos[2] = -data.xpos[model.body("left_foot").id][2]  # stand the robot on the floor
    mujoco.mj_forward(model, data)
    cam = model.camera("head").id
    with mujoco.Renderer(model, 320, 640) as r:
        times = []
        for _ in range(21):
            r.update_scene(data, camera=cam)
            r.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = False
            t = time.perf_counter()
            img = r.render()
            times.append(time.perf_counter() - t)
    assert img.std() > 5  # textured, not blank
    print(f"\ndrc_indoor head camera 640x320 RGB, shadows off: first {times[0] * 1e3:.1f} ms, "
          f"median {np.median(times[1:]) * 1e3:.1f} ms (camera at z = "
          f"{data.cam_xpos[cam][2]:.2f} m)")
