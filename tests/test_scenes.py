import numpy as np
import pytest

from nolo.simulator.scenes import (
    FAMILIES,
    TARGET_CATEGORIES,
    generate_scene,
    parse_scene_id,
    scene_id,
    split_of,
    split_scenes,
)


def test_split_sizes_match_the_paper():
    assert len(split_scenes("apartments", "train")) == 48
    assert len(split_scenes("apartments", "unseen_layout")) == 12
    assert len(split_scenes("apartments", "unseen_room")) == 15
    assert len(split_scenes("buildings", "train")) == 70
    assert len(split_scenes("buildings", "test")) == 20
    assert len(split_scenes("apartments", "all")) == 75 and len(split_scenes("buildings", "all")) == 90
    assert all(lay == 5 for _, lay in split_scenes("apartments", "unseen_layout"))
    assert {t for t, _ in split_scenes("apartments", "unseen_room")} == {13, 14, 15}
    assert not {t for t, _ in split_scenes("apartments", "train")} & {13, 14, 15}


def test_scene_is_a_pure_function_of_its_key():
    for fam, t, lay in [("apartments", 3, 2), ("buildings", 40, 1)]:
        assert generate_scene(fam, t, lay).to_dict() == generate_scene(fam, t, lay).to_dict()
    a, b = generate_scene("apartments", 3, 1), generate_scene("apartments", 3, 2)
    # same topology: rooms, doors and furniture agree; layouts move the targets
    assert a.rooms == b.rooms and a.doors == b.doors
    assert [o for o in a.objects if not o.is_target] == [o for o in b.objects if not o.is_target]
    assert [(o.x, o.z) for o in a.targets] != [(o.x, o.z) for o in b.targets]
    assert generate_scene("apartments", 4, 1).rooms != a.rooms


def test_scene_ids_round_trip_and_bad_input():
    for fam in FAMILIES:
        for t, lay in split_scenes(fam, "all")[:5]:
            assert parse_scene_id(scene_id(fam, t, lay)) == (fam, t, lay)
    for bad in ("kitchen-1", "apartments-3", ""):
        with pytest.raises(ValueError, match="not a scene id"):
            parse_scene_id(bad)
    with pytest.raises(ValueError, match="topology must be in 1..15"):
        generate_scene("apartments", 16, 1)
    with pytest.raises(ValueError, match="unknown scene family"):
        generate_scene("castles", 1, 1)
    with pytest.raises(ValueError, match="unknown split"):
        split_scenes("buildings", "unseen_room")


@pytest.mark.parametrize("family", FAMILIES)
def test_families_have_the_promised_shape(family):
    specs = [generate_scene(family, t, lay) for t, lay in split_scenes(family, "all")[:: 7 if family == "apartments" else 9]]
    for s in specs:
        assert 8 <= len(s.targets) <= 15, s.scene_id
        assert s.split == split_of(s.family, s.topology, s.layout)
        ids = [o.id for o in s.objects]
        assert ids == list(range(len(ids)))  # targets first, ids are indices
        if family == "buildings":
            assert len(s.rooms) >= 7  # a corridor and >= 6 rooms
    areas = np.mean([s.floor_area for s in specs])
    if family == "buildings":
        apartments = np.mean([generate_scene("apartments", t, 1).floor_area for t in range(1, 16)])
        assert areas > 3 * apartments


def test_target_categories_are_many_and_used():
    assert len({c[0] for c in TARGET_CATEGORIES}) >= 12
    used = {o.category for t in range(1, 16) for o in generate_scene("apartments", t, 1).targets}
    assert len(used) >= 12


def test_a_family_is_added_in_one_place(monkeypatch):
    """One FamilySpec in FAMILY_SPECS gives ids, parsing, splits and generation."""
    import dataclasses

    from nolo.simulator import scenes

    cottages = dataclasses.replace(scenes.FAMILY_SPECS["apartments"], name="cottages", topologies=4, layouts=2,
                                   train_topologies=3, train_layouts=1, id_format="cottages-{topology}-{layout}",
                                   id_pattern=r"cottages-(?P<topology>\d+)-(?P<layout>\d+)")
    monkeypatch.setitem(scenes.FAMILY_SPECS, "cottages", cottages)
    assert split_scenes("cottages", "all") == [(t, lay) for t in range(1, 5) for lay in (1, 2)]
    assert split_scenes("cottages", "train") == [(1, 1), (2, 1), (3, 1)]
    assert split_scenes("cottages", "unseen_layout") == [(1, 2), (2, 2), (3, 2)]
    assert split_scenes("cottages", "unseen_room") == [(4, 1), (4, 2)]
    assert parse_scene_id(scene_id("cottages", 4, 2)) == ("cottages", 4, 2)
    spec = generate_scene("cottages", 4, 2)
    assert spec.scene_id == "cottages-4-2" and spec.split == "unseen_room" and len(spec.targets) >= 8
    with pytest.raises(ValueError, match="topology must be in 1..4"):
        generate_scene("cottages", 5, 1)
