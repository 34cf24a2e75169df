"""Subgoal section: which gripper events the subgoal targets are built on, and where the end effector is.

Our addition to the paper (``himem.models.subgoal``, docs/stage3.md "Subgoal targets"): x~_t also predicts the
end-effector position at the next ``events`` gripper events (grasp or release) after t, taken from the demonstration.
Stage III weighs that loss with ``finetune.subgoal_weight``, Stage II with ``policy.lambda_sub``; the grounding warmup
(``policy.ground_steps``) finds the first grasp through the same gripper and position dims.

``horizons`` (Stage III only) adds targets that need no gripper: the end-effector position h steps after t, for a task
whose choices are not grasps (press_button: press again, or go to the white button). ``time_to_go`` (Stage III only)
adds the steps left in the episode, which a count-type cue decides long before the choice is made.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from himem.config.base import check


@dataclass
class SubgoalConfig:
    events: int = 0  # J: the subgoal head predicts the end-effector position at the next J gripper events after t;
    #                  0 = off (the paper's L_ft exactly)
    gripper_dims: list[int] = field(default_factory=lambda: [3])  # action dims of the gripper command (one per arm;
    #                                                                the suite's [dx, dy, dz, grip] per arm: 3, or 3,7)
    position_dims: list[int] = field(default_factory=lambda: [0, 1, 2])  # proprio dims of the end-effector position
    #                                                                       (the suite's [x, y, z, opening, holding])
    horizons: list[int] = field(default_factory=list)  # Stage III: a second head on x~_t predicts the end-effector
    #                                                    position h steps after t for each h (the episode's last step
    #                                                    where it ends sooner), weighed in L_sub too; [] = off
    time_to_go: bool = False  # Stage III: a head on x~_t predicts log(1 + the steps left in the episode), weighed in
    #                           L_sub too. Dense at every step and needs no gripper: where the cue sets how long the
    #                           rest takes (press_button's n presses), x~ must carry it after the cue is hidden

    def __post_init__(self):
        check(self.events >= 0, "subgoal.events", f"expected >= 0 (0 = off), got {self.events}")
        check(all(h >= 1 for h in self.horizons) and len(set(self.horizons)) == len(self.horizons), "subgoal.horizons",
              f"expected distinct step counts >= 1, e.g. subgoal.horizons=4,8; got {self.horizons}")
        for name in ("gripper_dims", "position_dims"):
            dims = getattr(self, name)
            check(len(dims) >= 1 and all(d >= 0 for d in dims) and len(set(dims)) == len(dims), f"subgoal.{name}",
                  f"expected distinct indices >= 0, e.g. subgoal.{name}=0,1,2; got {dims}")


PRESETS = {
    "tiny": SubgoalConfig(),
    # cpu: events=2: x~ predicts where the next two grasps/releases happen, so the memory tokens must carry the place
    # a cue names (put_back_block's spot): docs/stage3.md "Subgoal targets"
    "cpu": SubgoalConfig(events=2),
    "paper": SubgoalConfig(),
}
