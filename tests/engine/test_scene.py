"""The 3D scene in the run log (engine.scene): Foxglove's messages, checked
against the plant's kinematics, the SDK's message classes and the log."""

from __future__ import annotations

import copy
import math

import jsonschema
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from mcap.reader import make_reader

from engine.closed_loop import _slice, run_closed_loop
from engine.mcap_log import CHANNELS, RunLogWriter, read_run
from engine.scenario import FaultConfig
from engine.scene import (
    ENTITIES,
    PLATFORM_TF,
    REFERENCE_TF,
    SCENE_CHANNELS,
    STRUCTURE,
    SceneSpec,
    quaternion_of,
    scene_rows,
)
from plant.kinematics import leg_lengths, rotation_matrix

from .conftest import shortened, with_fault

EPOCH_NS = 1_700_000_000_123_456_789


def _write(path, rows, scene_spec=None, block=100):
    with RunLogWriter(path, chunk_size=32768, epoch_ns=EPOCH_NS) as w:
        if scene_spec is not None:
            w.add_scene(scene_spec)
        for a in range(0, len(rows.t), block):
            w.write_block(_slice(rows, a, min(len(rows.t), a + block)))


@pytest.fixture(scope="module")
def faulted_run(default_scenario):
    # Leg 2 floats (its default fail-safe) from 0.4 s: the scene marks it.
    sc = with_fault(shortened(default_scenario, 1.0), leg=2, time_s=0.4)
    return sc, run_closed_loop(sc, show_progress=False).rows


@pytest.fixture(scope="module")
def logs(tmp_path_factory, faulted_run):
    sc, rows = faulted_run
    d = tmp_path_factory.mktemp("scene")
    _write(d / "plain.mcap", rows)
    _write(d / "scene.mcap", rows, SceneSpec.from_scenario(sc))
    return d / "plain.mcap", d / "scene.mcap"


def _rotate(q, v):
    """v rotated by the unit quaternion q = (x, y, z, w): v + 2w (u x v) + 2 u x (u x v)."""
    u, w = np.array(q[:3]), q[3]
    c = np.cross(u, v)
    return v + 2 * w * c + 2 * np.cross(u, c)


def _xyz(p):
    return np.array([p["x"], p["y"], p["z"]])


def _xyzw(p):
    return np.array([p["x"], p["y"], p["z"], p["w"]])


def test_scene_joints_are_the_plant_kinematics(logs, faulted_run):
    sc, _ = faulted_run
    log = read_run(logs[1])
    g = sc.plant.geometry
    t = log.field("/platform/state", "t")
    q = log.field("/platform/state", "q")
    q_d = log.field("/platform/reference", "q_d")
    home = leg_lengths(g, np.zeros(3))
    entities = log.scene[ENTITIES]
    tfs, refs = log.scene[PLATFORM_TF], log.scene[REFERENCE_TF]
    assert len(entities) == len(tfs) == len(refs) == 50  # 1 s at 50 Hz
    for msg, tf, ref in zip(entities, tfs, refs, strict=True):
        (legs,) = msg["entities"]
        ns = legs["timestamp"]["sec"] * 10**9 + legs["timestamp"]["nsec"]
        k = int(np.argmin(np.abs(t - (ns - EPOCH_NS) * 1e-9)))
        assert abs(t[k] - (ns - EPOCH_NS) * 1e-9) < 1e-9
        ends = np.array([[_xyz(p) for p in line["points"]] for line in legs["lines"]])
        # Joint to joint: the distances are the IK leg lengths, and the logged
        # piston positions (x = l - l_home) say the same.
        lengths = np.linalg.norm(ends[:, 1] - ends[:, 0], axis=1)
        np.testing.assert_allclose(lengths, leg_lengths(g, q[k]), atol=2e-5)
        pos = [log.field(f"/cylinder/{i}", "position")[k] for i in range(1, 5)]
        np.testing.assert_allclose(lengths, home + pos, atol=2e-5)
        np.testing.assert_allclose(ends[:, 0], g.base_points, atol=1e-5)
        # The platform's frame carries its joints onto the legs' ends.
        rot = _xyzw(tf["rotation"])
        for i in range(4):
            np.testing.assert_allclose(_rotate(rot, g.platform_points[i]), ends[i, 1], atol=2e-5)
        np.testing.assert_allclose(
            [_rotate(_xyzw(ref["rotation"]), v) for v in np.eye(3)],
            rotation_matrix(q_d[k]).T, atol=1e-12,
        )  # fmt: skip
        # The failed leg is marked (grey parts, a label) once the controller
        # knows it has failed (the health it logs, after the diagnosis delay).
        failed = t[k] >= 0.4 + FaultConfig().diagnosis_delay_s - 1e-9
        labels = [x["text"] for x in legs["texts"]]
        assert labels == (["leg 2 passive / lost"] if failed else [])
        grey = [c["color"]["r"] == c["color"]["g"] == c["color"]["b"] for c in legs["cylinders"]]
        assert grey == [False] * 2 + [failed] * 2 + [False] * 4
    assert STRUCTURE in log.scene and len(log.scene[STRUCTURE]) == 1


def test_cylinder_parts_span_the_leg_and_show_the_pressures(logs, faulted_run):
    sc, _ = faulted_run
    log = read_run(logs[1])
    cyl = sc.plant.cylinder
    (legs,) = log.scene[ENTITIES][0]["entities"]
    for i in range(4):
        b, p = (_xyz(x) for x in legs["lines"][i]["points"])
        barrel, rod = legs["cylinders"][2 * i], legs["cylinders"][2 * i + 1]
        for part, start in ((barrel, b), (rod, None)):
            axis = _rotate(_xyzw(part["pose"]["orientation"]), np.array([0.0, 0.0, 1.0]))
            np.testing.assert_allclose(axis, (p - b) / np.linalg.norm(p - b), atol=1e-4)
            half = 0.5 * part["size"]["z"] * axis
            c = _xyz(part["pose"]["position"])
            if start is not None:  # the barrel starts at the base joint
                np.testing.assert_allclose(c - half, b, atol=2e-5)
            else:  # the rod ends at the platform joint
                np.testing.assert_allclose(c + half, p, atol=2e-5)
        p_a = log.field(f"/cylinder/{i + 1}", "p_A")[0]
        frac = (p_a - cyl.tank_pressure_pa) / (cyl.supply_pressure_pa - cyl.tank_pressure_pa)
        assert barrel["color"]["r"] == pytest.approx(frac, abs=1e-3)
        assert barrel["color"]["b"] == pytest.approx(1 - frac, abs=1e-3)


def _strict(schema):
    """The schema with every object closed (no field it does not name)."""
    s = copy.deepcopy(schema)

    def close(node):
        if isinstance(node, dict):
            if node.get("type") == "object":
                node["additionalProperties"] = False
                node["required"] = list(node["properties"])
            for v in node.values():
                close(v)
        elif isinstance(node, list):
            for v in node:
                close(v)

    close(s)
    return s


def _sdk(value, cls_name):
    """The message rebuilt with foxglove-sdk's classes (keyword-only: an
    unknown field or a wrong type raises)."""
    from foxglove import messages as m

    kids = {
        "timestamp": "Timestamp", "lifetime": "Duration", "pose": "Pose", "position": "Vector3",
        "orientation": "Quaternion", "rotation": "Quaternion", "translation": "Vector3",
        "size": "Vector3", "color": "Color", "colors": "Color", "points": "Point3",
        "entities": "SceneEntity", "metadata": "KeyValuePair", "lines": "LinePrimitive",
        "cylinders": "CylinderPrimitive", "spheres": "SpherePrimitive",
        "texts": "TextPrimitive", "arrows": "ArrowPrimitive", "cubes": "CubePrimitive",
        "triangles": "TriangleListPrimitive", "models": "ModelPrimitive",
        "deletions": "SceneEntityDeletion",
    }  # fmt: skip
    kw = {}
    for k, v in value.items():
        if k == "type" and cls_name == "LinePrimitive":
            kw[k] = [m.LinePrimitiveLineType.LineStrip, m.LinePrimitiveLineType.LineLoop,
                     m.LinePrimitiveLineType.LineList][v]  # fmt: skip
        elif isinstance(v, dict):
            kw[k] = _sdk(v, kids[k])
        elif isinstance(v, list) and k in kids:
            kw[k] = [_sdk(x, kids[k]) for x in v]
        else:
            kw[k] = v
    return getattr(m, cls_name)(**kw)


def test_messages_are_foxglove_well_known_messages(logs):
    log = read_run(logs[1])
    for topic, schema in SCENE_CHANNELS.items():
        assert log.schemas[topic]["title"] == schema["title"]
        strict = _strict(schema)
        name = schema["title"].split(".")[1]
        for msg in log.scene[topic][:3] + log.scene[topic][-2:]:
            jsonschema.validate(msg, strict)
            encoded = _sdk(msg, name).encode()  # protobuf through the SDK
            assert len(encoded) > 0
    with open(logs[1], "rb") as fh:
        summary = make_reader(fh).get_summary()
    names = {summary.schemas[c.schema_id].name for c in summary.channels.values()
             if c.topic in SCENE_CHANNELS}  # fmt: skip
    assert names == {"foxglove.FrameTransform", "foxglove.SceneUpdate"}
    assert all(c.message_encoding == "json" for c in summary.channels.values())


def _raw(path):
    out = {}
    with open(path, "rb") as fh:
        for _, channel, msg in make_reader(fh).iter_messages(log_time_order=False):
            out.setdefault(channel.topic, []).append((msg.log_time, msg.sequence, msg.data))
    return out


def test_log_grows_at_most_ten_percent_and_the_rows_are_unchanged(logs, capsys):
    plain, scene = logs
    a, b = _raw(plain), _raw(scene)
    for topic in CHANNELS:
        assert a[topic] == b[topic]
    assert set(b) - set(a) == set(SCENE_CHANNELS)
    growth = scene.stat().st_size / plain.stat().st_size - 1
    with capsys.disabled():
        print(f"\nscene log growth: {100 * growth:.1f} % ({plain.stat().st_size} -> "
              f"{scene.stat().st_size} B, 1 s at 1 kHz)")  # fmt: skip
    assert growth <= 0.10


def test_the_file_is_in_time_order(logs):
    with open(logs[1], "rb") as fh:
        times = [m.log_time for _, _, m in make_reader(fh).iter_messages(log_time_order=False)]
    assert times == sorted(times)


@settings(max_examples=60, deadline=None)
@given(
    period=st.sampled_from([1e-3, 2e-3, 1 / 500, 1 / 1200, 1 / 333]),
    rate=st.floats(1.0, 200.0),
    n=st.integers(1, 3000),
    cut=st.integers(0, 3000),
)
def test_scene_rows_one_per_interval_whatever_the_blocks(period, rate, n, cut):
    t = np.arange(n) * period
    rows = scene_rows(t, period, rate)
    cut = min(cut, n)
    split = np.concatenate((scene_rows(t[:cut], period, rate),
                            cut + scene_rows(t[cut:], period, rate)))  # fmt: skip
    np.testing.assert_array_equal(rows, split)
    # The first row of each 1 / rate interval, and no other, once rows are
    # denser than the scene.
    slots = np.floor(t * rate + 1e-9)
    expect = np.flatnonzero(np.diff(slots, prepend=-1.0) > 0)
    if period * rate < 1:
        np.testing.assert_array_equal(rows, expect)
    assert rows[0] == 0


@settings(max_examples=200, deadline=None)
@given(
    axis=st.tuples(*[st.floats(-1, 1)] * 3).filter(lambda a: np.linalg.norm(a) > 1e-3),
    angle=st.one_of(st.floats(-math.pi, math.pi), st.floats(math.pi - 1e-6, math.pi)),
)
def test_quaternion_of_a_rotation_rotates_as_the_matrix(axis, angle):
    u = np.array(axis) / np.linalg.norm(axis)
    k = np.array([[0, -u[2], u[1]], [u[2], 0, -u[0]], [-u[1], u[0], 0]])
    r = np.eye(3) + math.sin(angle) * k + (1 - math.cos(angle)) * k @ k  # Rodrigues
    q = quaternion_of(r)
    assert np.linalg.norm(q) == pytest.approx(1.0, abs=1e-12)
    for v in np.eye(3):
        np.testing.assert_allclose(_rotate(q, v), r @ v, atol=1e-9)
