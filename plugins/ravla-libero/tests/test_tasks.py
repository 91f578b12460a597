"""The four suites, as upstream defines them."""

import pytest

from ravla.embodiment import resolve_tasks
from ravla.errors import RavlaError
from ravla.registry import registry
from ravla_libero.embodiment import Libero
from ravla_libero.suites import MAX_STEPS, init_states, suite_tasks


def test_forty_tasks_in_four_suites_with_budgets():
    emb = Libero()
    groups = emb.groups()
    assert list(groups) == ["libero_spatial", "libero_object", "libero_goal", "libero_10"]
    assert all(len(v) == 10 for v in groups.values())
    tasks = emb.tasks()
    assert len(tasks) == 40
    assert tasks["libero_goal.put_the_bowl_on_the_stove"].instruction == "put the bowl on the stove"
    assert (
        tasks["libero_10.KITCHEN_SCENE3_turn_on_the_stove_and_put_the_moka_pot_on_it"].instruction
        == "turn on the stove and put the moka pot on it"
    )
    budgets = {s: {tasks[t].max_steps for t in ids} for s, ids in groups.items()}
    assert budgets == {"libero_spatial": {280}, "libero_object": {280}, "libero_goal": {300}, "libero_10": {520}}
    assert MAX_STEPS["libero_10"] == 520
    assert resolve_tasks(emb, ["libero_goal"], where="t") == groups["libero_goal"]


def test_libero_90_is_optional():
    assert "libero_90" not in Libero().groups()
    emb = Libero(Libero.Options(include_libero_90=True))
    assert len(emb.groups()["libero_90"]) == 90 and len(emb.tasks()) == 130


def test_upstream_order_and_init_states():
    spatial = suite_tasks("libero_spatial")
    assert spatial[0].name == "pick_up_the_black_bowl_between_the_plate_and_the_ramekin_and_place_it_on_the_plate"
    states = init_states(spatial[0].init_states)
    assert states.shape[0] == 50 and states.ndim == 2


def test_two_stage_goals_have_subgoals_closing_last():
    tasks = {t.name: t for t in suite_tasks("libero_10")}
    drawer = tasks["KITCHEN_SCENE4_put_the_black_bowl_in_the_bottom_drawer_of_the_cabinet_and_close_it"]
    assert drawer.goal == (
        ("in", "akita_black_bowl_1", "white_cabinet_1_bottom_region"),
        ("close", "white_cabinet_1_bottom_region"),
    )  # upstream lists close first
    assert drawer.info.subgoal == "in akita_black_bowl_1 white_cabinet_1_bottom_region"
    assert suite_tasks("libero_goal")[0].info.subgoal is None


def test_options_through_registry():
    reg = registry()
    spec = reg.options(
        "embodiments", {"kind": "libero", "image_size": 64, "cameras": ["agentview"]}, where="embodiment"
    )
    emb = reg.build("embodiments", spec)
    assert emb.spec().image_size == (64, 64) and emb.spec().cameras == ("agentview",)
    assert emb.spec().action_dim == 7 and emb.spec().state_dim == 8 and emb.spec().control_hz == 20.0
    with pytest.raises(RavlaError, match="embodiment.cameras"):
        reg.options("embodiments", {"kind": "libero", "cameras": ["front"]}, where="embodiment")
    with pytest.raises(RavlaError, match="extra field not permitted"):
        reg.options("embodiments", {"kind": "libero", "img_size": 64}, where="embodiment")
    with pytest.raises(RavlaError, match="unknown LIBERO task"):
        Libero().make_env("libero_goal.fly", 0)
