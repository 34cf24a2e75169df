"""The scripted expert on LIBERO-10 (LIBERO-Long): its goal list from BDDL-shaped dicts (here, without LIBERO), the
joint target it pushes a drawer shut to, and (in the LIBERO venv) two two-step tasks solved from init state 0 and the
one it refuses."""

import json
import subprocess
from types import SimpleNamespace

import numpy as np
import pytest
from test_libero_experts import ENV_PY, _env  # tests/bench is on sys.path under pytest

from himem.envclients import libero_expert as X

# object_sites_dict of LIBERO-10's scenes, as LIBERO builds it: the white cabinet's drawer regions move on their slides;
# the microwave's heating region does not (its door is a hinge of the microwave itself); table regions belong to no object
SITES = {"white_cabinet_1_bottom_region": SimpleNamespace(parent_name="white_cabinet_1",
                                                          joints=["white_cabinet_1_bottom_level"]),
         "white_cabinet_1_top_side": SimpleNamespace(parent_name="white_cabinet_1", joints=[]),
         "microwave_1_heating_region": SimpleNamespace(parent_name="microwave_1", joints=[]),
         "basket_1_contain_region": SimpleNamespace(parent_name="basket_1", joints=[]),
         "flat_stove_1_cook_region": SimpleNamespace(parent_name="flat_stove_1", joints=[]),
         "desk_caddy_1_back_contain_region": SimpleNamespace(parent_name="desk_caddy_1", joints=[]),
         "living_room_table_plate_right_region": SimpleNamespace(parent_name=None, joints=None)}
JOINTS = {"flat_stove_1": ["flat_stove_1_button"], "microwave_1": ["microwave_1_microjoint"], "basket_1": []}
DRAWER = ("white_cabinet_1_bottom_level",)


def _problem(goal, interest, language):
    return {"goal_state": goal, "obj_of_interest": interest, "language_instruction": language.split()}


def _parse(goal, interest, language, task="t"):
    return X.parse_goal(_problem(goal, interest, language), SITES, task, JOINTS)


def test_libero_10_goals_become_an_ordered_goal_list():
    # two pick-and-places into one region, in the BDDL's order
    assert _parse([["in", "alphabet_soup_1", "basket_1_contain_region"], ["in", "cream_cheese_1", "basket_1_contain_region"]],
                  ["alphabet_soup_1", "cream_cheese_1", "basket_1"], "put both the alphabet soup and the cream cheese box in the basket") \
        == [X.Goal("in", "alphabet_soup_1", "basket_1", "basket_1_contain_region"),
            X.Goal("in", "cream_cheese_1", "basket_1", "basket_1_contain_region")]
    # LIBERO-10 lists the Close first: the drawer is opened (already open: nothing to do), the bowl goes in, then it shuts
    assert _parse([["close", "white_cabinet_1_bottom_region"], ["in", "akita_black_bowl_1", "white_cabinet_1_bottom_region"]],
                  ["akita_black_bowl_1", "white_cabinet_1"], "put the black bowl in the bottom drawer of the cabinet and close it") \
        == [X.Goal("open", "white_cabinet_1", None, "white_cabinet_1_bottom_region", DRAWER),
            X.Goal("in", "akita_black_bowl_1", "white_cabinet_1", "white_cabinet_1_bottom_region"),
            X.Goal("close", "white_cabinet_1", None, "white_cabinet_1_bottom_region", DRAWER)]
    # a fixture closed by name reads the fixture's joints (the microwave's door; the expert refuses it when built)
    assert _parse([["in", "white_yellow_mug_1", "microwave_1_heating_region"], ["close", "microwave_1"]],
                  ["white_yellow_mug_1", "microwave_1"], "put the yellow and white mug in the microwave and close it") \
        == [X.Goal("in", "white_yellow_mug_1", "microwave_1", "microwave_1_heating_region"),
            X.Goal("close", "microwave_1", None, None, ("microwave_1_microjoint",))]
    # On a table region without "push": placed onto it; obj_of_interest may lead with what things go onto
    assert _parse([["on", "porcelain_mug_1", "plate_1"], ["on", "chocolate_pudding_1", "living_room_table_plate_right_region"]],
                  ["plate_1", "chocolate_pudding_1", "porcelain_mug_1"],
                  "put the white mug on the plate and put the chocolate pudding to the right of the plate") \
        == [X.Goal("on", "porcelain_mug_1", "plate_1", None),
            X.Goal("on", "chocolate_pudding_1", None, "living_room_table_plate_right_region")]
    assert _parse([["on", "porcelain_mug_1", "plate_1"], ["on", "white_yellow_mug_1", "plate_2"]],
                  ["plate_1", "plate_2", "white_yellow_mug_1", "porcelain_mug_1"],
                  "put the white mug on the left plate and put the yellow and white mug on the right plate") \
        == [X.Goal("on", "porcelain_mug_1", "plate_1", None), X.Goal("on", "white_yellow_mug_1", "plate_2", None)]
    assert [g.kind for g in _parse([["on", "moka_pot_1", "flat_stove_1_cook_region"],
                                    ["on", "moka_pot_2", "flat_stove_1_cook_region"], ["turnon", "flat_stove_1"]],
                                   ["moka_pot_1", "moka_pot_2", "flat_stove_1"], "put both moka pots on the stove")] \
        == ["on", "on", "turnon"]
    assert _parse([["turnon", "flat_stove_1"], ["on", "moka_pot_1", "flat_stove_1_cook_region"]], ["moka_pot_1", "flat_stove_1"],
                  "turn on the stove and put the moka pot on it") == \
        [X.Goal("turnon", "flat_stove_1", None, None, ("flat_stove_1_button",)),
         X.Goal("on", "moka_pot_1", "flat_stove_1", "flat_stove_1_cook_region")]
    assert _parse([["in", "black_book_1", "desk_caddy_1_back_contain_region"]], ["black_book_1", "desk_caddy_1"],
                  "pick up the book and place it in the back compartment of the caddy") == \
        [X.Goal("in", "black_book_1", "desk_caddy_1", "desk_caddy_1_back_contain_region")]


def test_libero_10_goals_the_expert_cannot_do_name_the_task_and_the_predicate():
    with pytest.raises(X.ExpertError, match=r"task t: goal predicate \(close basket_1\) is not one the scripted expert "
                                            r"solves: 'basket_1' has no joint to close"):
        _parse([["close", "basket_1"]], [], "close the basket")
    with pytest.raises(X.ExpertError, match=r"goal \(Close white_cabinet_1_top_side\): the expert closes a drawer"):
        _parse([["close", "white_cabinet_1_top_side"]], [], "close it")
    with pytest.raises(X.ExpertError, match=r"goal predicate \(turnoff flat_stove_1\) is not one"):
        _parse([["turnoff", "flat_stove_1"]], [], "turn off the stove")
    with pytest.raises(X.ExpertError, match="obj_of_interest starts with 'plate_1'"):  # a plate nothing goes onto
        _parse([["on", "porcelain_mug_1", "plate_2"]], ["plate_1", "porcelain_mug_1"], "put the mug on the plate")


def test_a_drawer_is_pushed_shut_just_past_the_predicates_bound():
    data = SimpleNamespace(qpos=np.array([-0.146, 0.002]))
    # LIBERO's WhiteCabinet: closed above 0 m (default_close_ranges 0..0.005), every joint of the region
    shut = X.Articulation([0, 1], [0, 1], 1, True, 0.0, 0.005, lambda q: q > 0.0, every=True)
    assert shut.want(data) == pytest.approx(0.0025) and not shut.holds(data)
    data.qpos[0] = 0.001
    assert shut.holds(data)
    data.qpos[1] = -0.01  # one joint still out: not closed
    assert not shut.holds(data)


def _eval(tmp_path, tasks):
    out = tmp_path / "eval"
    cmd = [str(ENV_PY), "-m", "himem.envclients.libero", "eval", "--policy", "expert", "--suite", "libero_10",
           "--tasks", tasks, "--episodes", "1", "--videos", "0", "--out", str(out), "--no-progress"]
    return out, subprocess.run(cmd, env=_env(), capture_output=True, text=True, check=False, timeout=900)


@pytest.mark.slow
@pytest.mark.libero
def test_in_the_libero_venv_the_expert_shuts_the_bowl_in_the_drawer_and_puts_both_moka_pots_on_the_stove(tmp_path):
    """Needs .venv-libero (`make env-libero`). LIBERO-10 task 3 (the bowl into the open bottom drawer, then Close: a
    push along the slide) and task 8 (two moka pots by their lids' knobs onto the stove, each to its own slot, and
    the stove on), init state 0, under the eval's protocol."""
    if not ENV_PY.exists():
        pytest.fail(f"no LIBERO venv at {ENV_PY}: run `make env-libero` first")
    out, r = _eval(tmp_path, "3,8")
    assert r.returncode == 0, r.stderr[-3000:]
    rows = [json.loads(line) for line in (out / "episodes.jsonl").read_text().splitlines()]
    got = {row["task_name"]: (row["success"], row["steps"]) for row in rows}
    assert set(got) == {"KITCHEN_SCENE4_put_the_black_bowl_in_the_bottom_drawer_of_the_cabinet_and_close_it",
                        "KITCHEN_SCENE8_put_both_moka_pots_on_the_stove"}
    for name, (ok, steps) in got.items():
        assert ok and steps < 400, (name, ok, steps)


@pytest.mark.slow
@pytest.mark.libero
def test_in_the_libero_venv_the_microwave_task_is_refused_by_name(tmp_path):
    """Needs .venv-libero. LIBERO-10 task 9 closes the microwave's hinged door, which the expert has no skill for:
    the eval stops when the expert is built, naming the task and the predicate."""
    if not ENV_PY.exists():
        pytest.fail(f"no LIBERO venv at {ENV_PY}: run `make env-libero` first")
    _, r = _eval(tmp_path, "9")
    assert r.returncode != 0
    assert "task KITCHEN_SCENE6_put_the_yellow_and_white_mug_in_the_microwave_and_close_it: goal (Close microwave_1)" in r.stderr
    assert "is a hinge (a door); the expert closes drawers (slides) only" in r.stderr
