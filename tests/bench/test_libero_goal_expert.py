"""The scripted expert on LIBERO-Goal: its goal list from BDDL-shaped dicts (here, without LIBERO), the joint targets
it drives drawers and knobs to, and (in the LIBERO venv) two tasks of different kinds solved from init state 0."""

import json
import subprocess
from types import SimpleNamespace

import numpy as np
import pytest
from test_libero_experts import ENV_PY, _env  # tests/bench is on sys.path under pytest

from himem.envclients import libero_expert as X

# object_sites_dict of LIBERO-Goal's scene, as LIBERO builds it: the cabinet's drawer regions move on their slides
SITES = {"wooden_cabinet_1_top_region": SimpleNamespace(parent_name="wooden_cabinet_1", joints=["wooden_cabinet_1_top_level"]),
         "wooden_cabinet_1_middle_region": SimpleNamespace(parent_name="wooden_cabinet_1",
                                                           joints=["wooden_cabinet_1_middle_level"]),
         "wooden_cabinet_1_top_side": SimpleNamespace(parent_name="wooden_cabinet_1", joints=[]),
         "flat_stove_1_cook_region": SimpleNamespace(parent_name="flat_stove_1", joints=[]),
         "wine_rack_1_top_region": SimpleNamespace(parent_name="wine_rack_1", joints=[]),
         "main_table_stove_front_region": SimpleNamespace(parent_name=None, joints=None)}
JOINTS = {"flat_stove_1": ["flat_stove_1_button"], "wine_rack_1": [], "akita_black_bowl_1": ["akita_black_bowl_1_joint0"]}


def _problem(goal, interest, language):
    return {"goal_state": goal, "obj_of_interest": interest, "language_instruction": language.split()}


def test_libero_goal_predicates_become_an_ordered_goal_list():
    parse = lambda goal, interest, language, task="t": X.parse_goal(_problem(goal, interest, language), SITES, task, JOINTS)
    assert parse([["open", "wooden_cabinet_1_middle_region"]], ["wooden_cabinet_1_middle_region"],
                 "Open the middle layer of the drawer") == \
        [X.Goal("open", "wooden_cabinet_1", None, "wooden_cabinet_1_middle_region", ("wooden_cabinet_1_middle_level",))]
    # a drawer's region as an In target: the drawer is opened first, then the bowl goes in
    assert parse([["in", "akita_black_bowl_1", "wooden_cabinet_1_top_region"]], ["akita_black_bowl_1"],
                 "Open the top layer of the drawer and put the bowl inside") == \
        [X.Goal("open", "wooden_cabinet_1", None, "wooden_cabinet_1_top_region", ("wooden_cabinet_1_top_level",)),
         X.Goal("in", "akita_black_bowl_1", "wooden_cabinet_1", "wooden_cabinet_1_top_region")]
    # On a fixture's region site: pick and place onto it, the site's parent the target
    assert parse([["on", "akita_black_bowl_1", "flat_stove_1_cook_region"]], ["akita_black_bowl_1"],
                 "Put the bowl on the stove") == \
        [X.Goal("on", "akita_black_bowl_1", "flat_stove_1", "flat_stove_1_cook_region")]
    assert parse([["on", "wine_bottle_1", "wine_rack_1_top_region"]], ["wine_bottle_1"], "Put the wine bottle on the rack") \
        == [X.Goal("on", "wine_bottle_1", "wine_rack_1", "wine_rack_1_top_region")]
    assert parse([["on", "cream_cheese_1", "akita_black_bowl_1"]], ["cream_cheese_1"], "Put the cream cheese on the bowl") \
        == [X.Goal("on", "cream_cheese_1", "akita_black_bowl_1", None)]
    # a table region belongs to no object: pushed onto, when the instruction says push, else placed onto
    assert parse([["on", "plate_1", "main_table_stove_front_region"]], ["plate_1"], "Push the plate to the front of the stove") \
        == [X.Goal("push", "plate_1", None, "main_table_stove_front_region")]
    assert parse([["on", "plate_1", "main_table_stove_front_region"]], ["plate_1"], "Put the plate in front of the stove") \
        == [X.Goal("on", "plate_1", None, "main_table_stove_front_region")]
    assert parse([["turnon", "flat_stove_1"]], ["flat_stove_1"], "Turn on the stove") == \
        [X.Goal("turnon", "flat_stove_1", None, None, ("flat_stove_1_button",))]
    # And goals run in order; the first object moved must lead obj_of_interest
    assert [g.kind for g in parse([["turnon", "flat_stove_1"], ["on", "akita_black_bowl_1", "flat_stove_1_cook_region"]],
                                  ["akita_black_bowl_1"], "Turn on the stove and put the bowl on it")] == ["turnon", "on"]


def test_goals_the_expert_cannot_do_name_the_task_and_the_predicate():
    parse = lambda goal, task="KITCHEN_SCENE3_turn_off_the_stove": X.parse_goal(_problem(goal, [], "do it"), SITES, task, JOINTS)
    with pytest.raises(X.ExpertError, match=r"task KITCHEN_SCENE3_turn_off_the_stove: goal predicate \(turnoff flat_stove_1\) "
                                            r"is not one the scripted expert solves"):
        parse([["turnoff", "flat_stove_1"]])
    with pytest.raises(X.ExpertError, match=r"goal \(Open wooden_cabinet_1_top_side\): the expert opens a drawer"):
        parse([["open", "wooden_cabinet_1_top_side"]])
    with pytest.raises(X.ExpertError, match=r"goal \(TurnOn wine_rack_1\): 'wine_rack_1' has no joint to turn"):
        parse([["turnon", "wine_rack_1"]])
    with pytest.raises(X.ExpertError, match=r"goal region 'nowhere' of \(in a nowhere\) is not one of the env's sites"):
        parse([["in", "a", "nowhere"]])


def test_an_articulation_is_driven_inside_the_predicates_range():
    data = SimpleNamespace(qpos=np.zeros(3))
    drawer = X.Articulation([0], [0], 1, True, -0.16, -0.14, lambda q: q < -0.14)  # LIBERO's WoodenCabinet
    knob = X.Articulation([1], [1], 2, False, 0.5, 2.1, lambda q: q >= 0.5)  # LIBERO's FlatStove
    assert drawer.want(data) == pytest.approx(-0.15) and not drawer.holds(data)
    # opened only so that a bowl goes in (no Open predicate): 1 cm short of the open range
    assert drawer.want(data, short=True) == pytest.approx(-0.14 + X.OPEN_SHORT)
    assert knob.want(data) == pytest.approx(0.8)
    data.qpos[:] = [-0.15, 0.6, 0.0]
    assert drawer.holds(data) and knob.holds(data) and drawer.want(data) == pytest.approx(-0.15)


@pytest.mark.slow
@pytest.mark.libero
def test_in_the_libero_venv_the_expert_opens_the_drawer_and_puts_the_bowl_on_the_stove(tmp_path):
    """Needs .venv-libero (`make env-libero`). LIBERO-Goal task 0 (Open a drawer: grasp its handle, pull along its
    slide) and task 1 (On a fixture's region site: pick and place), init state 0, under the eval's protocol."""
    if not ENV_PY.exists():
        pytest.fail(f"no LIBERO venv at {ENV_PY}: run `make env-libero` first")
    out = tmp_path / "eval"
    cmd = [str(ENV_PY), "-m", "himem.envclients.libero", "eval", "--policy", "expert", "--suite", "libero_goal",
           "--tasks", "0,1", "--episodes", "1", "--videos", "0", "--out", str(out), "--no-progress"]
    r = subprocess.run(cmd, env=_env(), capture_output=True, text=True, check=False, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    rows = [json.loads(line) for line in (out / "episodes.jsonl").read_text().splitlines()]
    got = {row["task_name"]: (row["success"], row["steps"]) for row in rows}
    assert set(got) == {"open_the_middle_drawer_of_the_cabinet", "put_the_bowl_on_the_stove"}
    for name, (ok, steps) in got.items():
        assert ok and steps < 300, (name, ok, steps)
