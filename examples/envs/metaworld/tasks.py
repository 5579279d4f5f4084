"""Meta-World's task catalogue as data: task names and groups, instructions, views and widths.

Importing it imports no simulator (``metaworld``, ``mujoco``); the env, the collector and the
data sets read it. The instructions of :data:`INSTRUCTIONS` are also the default vocabulary
of :class:`examples.datasets.tokenizer.InstructionTokenizer` (kept so that every collection
tokenises as before).
"""

from __future__ import annotations

__all__ = [
    "ACTION_DIM",
    "DEFAULT_TASKS",
    "INSTRUCTIONS",
    "MAX_STEPS",
    "OBS_DIM",
    "PROPRIO_DIM",
    "TASKS_ALL",
    "TASKS_MT10",
    "TASKS_OTHER",
    "TASK_GROUPS",
    "VIEWS",
    "check_task",
    "expand_tasks",
    "task_instructions_of",
]


OBS_DIM = 39


ACTION_DIM = 4


PROPRIO_DIM = 4


MAX_STEPS = 500


TASKS_MT10: tuple[str, ...] = (
    "reach",
    "push",
    "pick-place",
    "door-open",
    "drawer-open",
    "drawer-close",
    "button-press-topdown",
    "peg-insert-side",
    "window-open",
    "window-close",
)


# The main job trains on all of MT10. The goal of reach, push and pick-place is a site named
# "goal" (site group 0, a 2 cm sphere drawn by mujoco's default visual options, moved on every
# reset): the only mark of the target in the image. At the default camera (1.0 m from the
# look-at point; 1.2 m before) it covers about 27 pixels of the 128 px render, about 15 of the
# policy's 96 px image (11 at 1.2 m), the puck about 22, and the end-effector, object and goal
# of the expert episodes of every MT10 task stay at least 10% of the image side inside the
# border (``python -m examples.studies.target_visibility``; docs/results/target_visibility).
DEFAULT_TASKS: tuple[str, ...] = TASKS_MT10


#: Meta-World's 50 v3 tasks (metaworld 3.1.1's ``ALL_V3_ENVIRONMENTS``, ``-v3`` dropped); they :
#:share MT10's robot, table and cameras.
TASKS_ALL: tuple[str, ...] = (
    "assembly", "basketball", "bin-picking", "box-close", "button-press-topdown",
    "button-press-topdown-wall", "button-press", "button-press-wall", "coffee-button",
    "coffee-pull", "coffee-push", "dial-turn", "disassemble", "door-close", "door-lock",
    "door-open", "door-unlock", "hand-insert", "drawer-close", "drawer-open", "faucet-open",
    "faucet-close", "hammer", "handle-press-side", "handle-press", "handle-pull-side",
    "handle-pull", "lever-pull", "pick-place-wall", "pick-out-of-hole", "pick-place",
    "plate-slide", "plate-slide-side", "plate-slide-back", "plate-slide-back-side",
    "peg-insert-side", "peg-unplug-side", "soccer", "stick-push", "stick-pull", "push",
    "push-wall", "push-back", "reach", "reach-wall", "shelf-place", "sweep-into", "sweep",
    "window-open", "window-close",
)  # fmt: skip


#: The 40 tasks outside MT10: a pre-training corpus for the frozen priors that no MT10 : evaluation
#:shares a task with.
TASKS_OTHER: tuple[str, ...] = tuple(t for t in TASKS_ALL if t not in TASKS_MT10)


#: Names for groups of tasks wherever a list of tasks is asked for (``--tasks other40``).
TASK_GROUPS: dict[str, tuple[str, ...]] = {"mt10": TASKS_MT10, "other40": TASKS_OTHER}


INSTRUCTIONS: dict[str, tuple[str, ...]] = {
    "reach": (
        "reach the goal position",
        "move the gripper to the target",
        "reach toward the marked point",
    ),
    "push": (
        "push the puck to the goal",
        "slide the puck to the target",
        "push the object to the marked spot",
    ),
    "pick-place": (
        "pick up the puck and place it at the goal",
        "grasp the object and move it to the target",
        "pick the puck and put it at the marked point",
    ),
    "door-open": (
        "open the door",
        "pull the door open",
        "swing the door open by its handle",
    ),
    "drawer-open": (
        "open the drawer",
        "pull the drawer out",
        "pull the drawer handle to open it",
    ),
    "drawer-close": (
        "close the drawer",
        "push the drawer shut",
        "push the drawer closed",
    ),
    "button-press-topdown": (
        "press the button from the top",
        "push the button down",
        "press down on the red button",
    ),
    "peg-insert-side": (
        "insert the peg into the hole",
        "put the peg in the side hole",
        "pick up the peg and insert it sideways",
    ),
    "window-open": (
        "open the window",
        "slide the window open",
        "push the window handle to open it",
    ),
    "window-close": (
        "close the window",
        "slide the window shut",
        "push the window handle to close it",
    ),
}


VIEWS: tuple[str, ...] = ("main", "left", "right", "wrist")


def check_task(task: str) -> str:
    """Return ``task`` if it is a Meta-World task name (one of :data:`TASKS_ALL`), else raise a
    ValueError listing valid ones."""
    if task not in TASKS_ALL:
        hint = " (drop the '-v3' suffix)" if task.removesuffix("-v3") in TASKS_ALL else ""
        raise ValueError(
            f"unknown Meta-World task {task!r}{hint}; valid names: {', '.join(TASKS_ALL)}"
        )
    return task


def expand_tasks(names: list[str] | tuple[str, ...]) -> tuple[str, ...]:
    """Task names with the groups of :data:`TASK_GROUPS` (``mt10``, ``other40``) expanded."""
    out: list[str] = []
    for name in names:
        out += TASK_GROUPS.get(name, (name,))
    return tuple(out)


def task_instructions_of(task: str) -> tuple[str, ...]:
    """The phrasings of ``task``: MT10's own (:data:`INSTRUCTIONS`), else its name in words."""
    return INSTRUCTIONS.get(check_task(task), (task.replace("-", " "),))
