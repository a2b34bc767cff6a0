from __future__ import annotations

from calibration.templates import KEYPOINT_NAMES as TEMPLATE_NAMES
from keypoints import schema


def test_names_are_the_template_contract():
    assert schema.KEYPOINT_NAMES == TEMPLATE_NAMES
    assert schema.NUM_KEYPOINTS == 12
    assert schema.KEYPOINT_NAMES[0] == "left_front_wheel"
    assert schema.KEYPOINT_NAMES[11] == "upper_right_rearwindow"


def test_flip_pairs_swap_left_and_right_names():
    perm = schema.flip_permutation()
    assert sorted(perm) == list(range(12))
    assert all(perm[perm[i]] == i for i in range(12))  # an involution
    for a, b in schema.FLIP_PAIRS:
        na, nb = schema.KEYPOINT_NAMES[a], schema.KEYPOINT_NAMES[b]
        assert na.replace("left", "X") == nb.replace("right", "X"), (na, nb)


def test_planes_partition_the_keypoints():
    idx = sorted(i for plane in schema.PLANES.values() for i in plane)
    assert idx == list(range(12))
    assert all("wheel" in schema.KEYPOINT_NAMES[i] for i in schema.PLANES["wheels"])
    assert all("light" in schema.KEYPOINT_NAMES[i] for i in schema.PLANES["lights"])


def test_skeleton_is_connected_and_flip_symmetric():
    edges = set(schema.SKELETON)
    assert all(0 <= a < 12 and 0 <= b < 12 and a != b for a, b in edges)
    seen, todo = {0}, [0]
    while todo:
        n = todo.pop()
        for a, b in edges:
            for x, y in ((a, b), (b, a)):
                if x == n and y not in seen:
                    seen.add(y)
                    todo.append(y)
    assert seen == set(range(12))
    perm = schema.flip_permutation()
    undirected = {frozenset(e) for e in edges}
    assert {frozenset((perm[a], perm[b])) for a, b in edges} == undirected


def test_class_id_lists_valid_names():
    assert schema.class_id("bus") == 4
    try:
        schema.class_id("tank")
    except schema.LabelError as exc:
        assert "car" in str(exc) and "truck" in str(exc)
    else:
        raise AssertionError("unknown class accepted")
