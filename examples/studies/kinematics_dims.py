"""Action dimensionality with a real robot model: 1, 2 and 4 Franka Panda arms (7, 14, 28 joints).

The paper's argument for AML is that clean actions lie on a low-dimensional manifold while
velocity and noise targets fill the whole action space, so predicting the clean chunk should
degrade less as the action dimension grows. This study tests that on joint-space imitation
with the Panda URDF (:class:`geometry.sim.kinematics.RobotKinematics`, the ``kinematics``
extra), for ``A`` independent arms:

* **Expert.** Per arm: a start configuration near the ready pose, a reachable target for the
  end-effector and an obstacle halfway between the start and the target. The expert goes
  around the obstacle on one side, drawn at random (two modes the start does not reveal): IK
  (keeping the start orientation) for a via point 12 cm to the left or right of the obstacle
  and for the target, then a smooth joint path through start, via and goal configurations
  (a quadratic Bezier in joint space passing through the via configuration at mid-time,
  timed by the minimum-jerk profile), ``--episode-steps`` steps.
* **Policy.** An :class:`aml.AMLHead` (preset ``small``) conditioned on one token per arm
  (target and obstacle position) and on the joint state, predicting the next ``H`` joint
  positions (normalised by the joint limits); trained for ``--steps`` steps with each
  prediction target (``action``, ``velocity``, ``noise``) and one time sampler
  (``LogitNormalTime(-0.8, 0.8)``).
* **Closed loop.** On new episodes the policy executes the first ``H // 2`` positions of each
  chunk and predicts again, for the expert's duration plus 25%. Reported per
  (arms, prediction, chunk): the end-effector error at the end (metres, through forward
  kinematics; the worst arm of an episode), success (every arm within 2 cm of its target,
  with its 95% Wilson interval), the RMS joint jerk of the executed path, the share of
  episodes that leave the joint limits, and the share that passes within 5 cm of an obstacle
  (what averaging the two modes does).

Run: ``python -m examples.studies.kinematics_dims`` (18 configurations: 3 arm counts x 3
targets x chunks 8 and 16, about an hour on 2 CPU cores; ``--chunks 8 16 30`` adds the
longest chunk for about as much again); ``--quick`` for CI. Each configuration is stored in
``<out>/units/`` as it finishes.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path
from typing import Any

import torch
from einops import rearrange, repeat
from torch import Tensor, nn

from aml import AMLHead
from aml.flow import LogitNormalTime
from examples.harness import finish, parser, start, unit
from examples.studies.stats import wilson_interval
from examples.tables import markdown_table
from examples.train.schedule import cosine_with_warmup

__all__ = ["ArmPolicy", "build_parser", "expert_episodes", "main", "rollout"]

READY = (0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.8)  # a ready pose of the Panda, radians
VIA_OFFSET = 0.12  # metres to the side of the obstacle
SUCCESS_M = 0.02
CLEARANCE_M = 0.05
PREDICTIONS = ("action", "velocity", "noise")


def build_parser() -> argparse.ArgumentParser:
    ap = parser("kinematics_dims", __doc__, batch_size=128)
    add = ap.add_argument
    add("--arms", type=int, nargs="+", default=[1, 2, 4], help="arm counts (7 joints each)")
    add("--chunks", type=int, nargs="+", default=[8, 16], help="chunk lengths H")
    add("--predictions", nargs="+", default=list(PREDICTIONS), choices=PREDICTIONS)
    add("--train-episodes", type=int, default=400)
    add("--test-episodes", type=int, default=200)
    add("--episode-steps", type=int, default=40)
    add("--steps", type=int, default=2000, help="training steps")
    add("--lr", type=float, default=3e-4)
    add("--inference-steps", type=int, default=4)
    return ap


def _kinematics():
    from geometry.sim.kinematics import RobotKinematics

    return RobotKinematics.panda()


def expert_episodes(kin, n: int, arms: int, steps: int, seed: int) -> dict[str, Tensor]:
    """``n`` expert episodes of ``arms`` arms: joints ``q [n, steps + 1, 7 * arms]``, targets
    and obstacles ``[n, arms, 3]``, the mode ``side [n, arms]`` (+1 / -1). Episodes whose IK
    does not converge (5 mm) are drawn again."""
    g = torch.Generator().manual_seed(seed)
    ready = torch.tensor(READY)
    out_q, out_t, out_o, out_s = [], [], [], []
    need = n * arms
    while sum(len(x) for x in out_q) < need:
        m = 2 * (need - sum(len(x) for x in out_q)) + 8
        q0 = kin.clamp(ready + 0.1 * torch.randn(m, 7, generator=g))
        pose0 = kin.fk(q0)
        p0 = pose0[:, :3, 3]
        lo, hi = torch.tensor([0.35, -0.3, 0.2]), torch.tensor([0.65, 0.3, 0.55])
        target = lo + (hi - lo) * torch.rand(m, 3, generator=g)
        keep = (target - p0).norm(dim=-1) > 0.15
        side = torch.where(torch.rand(m, generator=g) < 0.5, 1.0, -1.0)
        obstacle = (p0 + target) / 2
        d = target - p0
        lateral = torch.stack([-d[:, 1], d[:, 0], torch.zeros(m)], dim=-1)
        lateral = lateral / lateral.norm(dim=-1, keepdim=True).clamp(min=1e-6)
        via = obstacle + VIA_OFFSET * side[:, None] * lateral

        r_via = _ik_position(kin, pose0, via, q0, g)
        r_goal = _ik_position(kin, pose0, target, r_via.q, g)
        ok = keep & (r_via.position_error < 5e-3) & (r_goal.position_error < 5e-3)
        s = torch.linspace(0, 1, steps + 1)
        s = 10 * s**3 - 15 * s**4 + 6 * s**5  # minimum-jerk timing
        control = 2 * r_via.q - (q0 + r_goal.q) / 2  # the Bezier passes q_via at s = 1/2
        a, b, c = (x[:, None] for x in (q0, control, r_goal.q))
        w = s[None, :, None]
        q = (1 - w) ** 2 * a + 2 * w * (1 - w) * b + w**2 * c  # [m, steps + 1, 7]
        out_q.append(q[ok])
        out_t.append(target[ok])
        out_o.append(obstacle[ok])
        out_s.append(side[ok])
    q, t, o, s = (torch.cat(x)[:need] for x in (out_q, out_t, out_o, out_s))
    return {
        "q": rearrange(q, "(n a) t j -> n t (a j)", a=arms),
        "target": rearrange(t, "(n a) c -> n a c", a=arms),
        "obstacle": rearrange(o, "(n a) c -> n a c", a=arms),
        "side": rearrange(s, "(n a) -> n a", a=arms),
    }


def _ik_position(kin, pose: Tensor, p: Tensor, guess: Tensor, g: torch.Generator):
    """IK for position ``p [m, 3]`` with the orientation of ``pose [m, 4, 4]``."""
    goal = pose.clone()
    goal[:, :3, 3] = p
    return kin.ik(goal, q0=guess, rotation_weight=0.1, generator=g)


class ArmPolicy(nn.Module):
    """One token per arm (target, obstacle) and the joint state -> a chunk of joint positions."""

    def __init__(self, arms: int, horizon: int, prediction: str, dim: int = 128) -> None:
        super().__init__()
        self.arms = arms
        self.embed = nn.Linear(6, dim)
        self.arm_embed = nn.Parameter(torch.zeros(arms, dim))
        nn.init.normal_(self.arm_embed, std=0.02)
        self.head = AMLHead(
            7 * arms,
            horizon,
            dim,
            state_dim=7 * arms,
            hidden_dim=128,
            depth=4,
            num_heads=4,
            prediction=prediction,
            time_sampler=LogitNormalTime(),
        )

    def context(self, target: Tensor, obstacle: Tensor) -> Tensor:
        return self.embed(torch.cat([target, obstacle], dim=-1)) + self.arm_embed


def _normalizer(kin, arms: int):
    lo, hi = kin.lower.float(), kin.upper.float()
    mid, half = (
        repeat((lo + hi) / 2, "j -> (a j)", a=arms),
        repeat((hi - lo) / 2, "j -> (a j)", a=arms),
    )
    return (lambda q: (q - mid) / half), (lambda x: x * half + mid)


def _chunks(q: Tensor, horizon: int) -> tuple[Tensor, Tensor, Tensor]:
    """Every (episode, step): state ``q_t``, the next ``horizon`` positions (the last repeated
    past the end) and their padding mask."""
    n, t1, d = q.shape
    idx = torch.arange(t1 - 1)[:, None] + 1 + torch.arange(horizon)[None]  # [T, H]
    pad = idx > t1 - 1
    idx = idx.clamp(max=t1 - 1)
    states = q[:, :-1]
    actions = q[:, idx]  # [n, T, H, d]
    return (
        rearrange(states, "n t d -> (n t) d"),
        rearrange(actions, "n t h d -> (n t) h d"),
        repeat(pad, "t h -> (n t) h", n=n),
    )


def train(policy: ArmPolicy, data: dict, norm, args: argparse.Namespace, seed: int) -> float:
    states, actions, pad = _chunks(norm(data["q"]), policy.head.horizon)
    t_steps = data["q"].shape[1] - 1
    target = repeat(data["target"], "n a c -> (n t) a c", t=t_steps)
    obstacle = repeat(data["obstacle"], "n a c -> (n t) a c", t=t_steps)
    opt = torch.optim.AdamW(policy.parameters(), lr=args.lr, weight_decay=1e-4)
    g = torch.Generator().manual_seed(seed)
    loss = float("nan")
    for step in range(args.steps):
        for group in opt.param_groups:
            group["lr"] = args.lr * cosine_with_warmup(step, warmup=100, total=args.steps)
        idx = torch.randint(0, len(states), (args.batch_size,), generator=g)
        out = policy.head(
            policy.context(target[idx], obstacle[idx]),
            actions[idx],
            state=states[idx],
            action_mask=~pad[idx],
            generator=g,
        )
        opt.zero_grad(set_to_none=True)
        out.loss.backward()
        torch.nn.utils.clip_grad_norm_(policy.parameters(), 1.0)
        opt.step()
        loss = float(out.loss.detach())
    return loss


@torch.no_grad()
def rollout(
    policy: ArmPolicy, kin, data: dict, norm, unnorm, *, steps: int, num_steps: int, seed: int
) -> dict[str, Tensor]:
    """Closed loop from each episode's start: execute ``H // 2`` positions per chunk."""
    g = torch.Generator().manual_seed(seed)
    q = data["q"][:, 0]
    arms = policy.arms
    context = policy.context(data["target"], data["obstacle"])
    path = [q]
    execute = max(1, policy.head.horizon // 2)
    while len(path) <= steps:
        chunk = unnorm(
            policy.head.predict_action(context, state=norm(q), num_steps=num_steps, generator=g)
        )
        for k in range(min(execute, steps + 1 - len(path))):
            path.append(chunk[:, k])
        q = kin.clamp(rearrange(path[-1], "n (a j) -> (n a) j", a=arms))
        q = rearrange(q, "(n a) j -> n (a j)", a=arms)
    executed = torch.stack(path, dim=1)  # [n, steps + 1, 7A], as predicted (before clamping)
    per_arm = rearrange(executed, "n t (a j) -> (n a) t j", a=arms)
    ee = kin.fk(kin.clamp(per_arm))[..., :3, 3]  # [(n a), t, 3]
    final_err = (ee[:, -1] - rearrange(data["target"], "n a c -> (n a) c")).norm(dim=-1)
    clearance = (ee - rearrange(data["obstacle"], "n a c -> (n a) 1 c")).norm(dim=-1).amin(1)
    viol = kin.limit_violation(per_arm).amax(dim=(1, 2)) > 0
    d3 = torch.diff(executed, n=3, dim=1)
    return {
        "final_error": rearrange(final_err, "(n a) -> n a", a=arms).amax(1),
        "near_obstacle": rearrange(clearance < CLEARANCE_M, "(n a) -> n a", a=arms).any(1),
        "limit_violation": rearrange(viol, "(n a) -> n a", a=arms).any(1),
        "jerk": d3.norm(dim=-1).pow(2).mean(dim=1).sqrt(),
    }


def run(args: argparse.Namespace, arms: int, prediction: str, horizon: int) -> dict[str, Any]:
    kin = _kinematics()
    steps = args.episode_steps
    train_data = expert_episodes(kin, args.train_episodes, arms, steps, seed=arms)
    test_data = expert_episodes(kin, args.test_episodes, arms, steps, seed=10_000 + arms)
    norm, unnorm = _normalizer(kin, arms)
    torch.manual_seed(0)
    policy = ArmPolicy(arms, horizon, prediction)
    loss = train(policy, train_data, norm, args, seed=0)
    policy.eval()
    horizon_steps = math.ceil(1.25 * steps)
    r = rollout(
        policy,
        kin,
        test_data,
        norm,
        unnorm,
        steps=horizon_steps,
        num_steps=args.inference_steps,
        seed=1,
    )
    expert = rollout_expert(kin, test_data)
    k = int((r["final_error"] < SUCCESS_M).sum())
    n = len(r["final_error"])
    return {
        "success": k / n,
        "k": k,
        "n": n,
        "ci95": list(wilson_interval(k, n)),
        "final_error_median": float(r["final_error"].median()),
        "near_obstacle": float(r["near_obstacle"].float().mean()),
        "limit_violation": float(r["limit_violation"].float().mean()),
        "jerk": float(r["jerk"].mean()),
        "expert_jerk": expert["jerk"],
        "expert_near_obstacle": expert["near_obstacle"],
        "final_loss": loss,
    }


@torch.no_grad()
def rollout_expert(kin, data: dict) -> dict[str, float]:
    arms = data["target"].shape[1]
    per_arm = rearrange(data["q"], "n t (a j) -> (n a) t j", a=arms)
    ee = kin.fk(per_arm)[..., :3, 3]
    clearance = (ee - rearrange(data["obstacle"], "n a c -> (n a) 1 c")).norm(dim=-1).amin(1)
    d3 = torch.diff(data["q"], n=3, dim=1)
    return {
        "jerk": float(d3.norm(dim=-1).pow(2).mean(dim=1).sqrt().mean()),
        "near_obstacle": float((clearance < CLEARANCE_M).float().mean()),
    }


def format_table(results: dict[str, Any]) -> str:
    header = ["arms (joints)", "prediction", "chunk", "success [95% CI]"]
    header += ["median final error (cm)", "near obstacle", "limit violations", "jerk (expert)"]
    rows = []
    for r in results["runs"]:
        lo, hi = r["ci95"]
        rows.append([
            f"{r['arms']} ({7 * r['arms']})", r["prediction"], r["chunk"],
            f"{r['success'] * 100:.1f}% [{lo * 100:.1f}, {hi * 100:.1f}]",
            f"{r['final_error_median'] * 100:.2f}", f"{r['near_obstacle'] * 100:.0f}%",
            f"{r['limit_violation'] * 100:.0f}%", f"{r['jerk']:.4f} ({r['expert_jerk']:.4f})",
        ])  # fmt: skip
    return markdown_table(header, rows) + "\n"


def plot(doc: dict[str, Any], path: Path) -> None:
    """Success (top) and the median final error of the worst arm (bottom, log scale: success
    within 2 cm reaches 0 for every target at 4 arms, the error still ranks them) against the
    action dimension, one column per chunk length."""
    import matplotlib.pyplot as plt

    runs = doc["results"]["runs"]
    chunks = sorted({r["chunk"] for r in runs})
    fig, axes = plt.subplots(2, len(chunks), figsize=(4 * len(chunks), 6.4), squeeze=False)
    for col, h in enumerate(chunks):
        top, bottom = axes[0][col], axes[1][col]
        for pred in PREDICTIONS:
            rs = sorted(
                (r for r in runs if r["chunk"] == h and r["prediction"] == pred),
                key=lambda r: r["arms"],
            )
            if rs:
                dims = [7 * r["arms"] for r in rs]
                top.plot(dims, [r["success"] * 100 for r in rs], "o-", label=pred)
                bottom.plot(dims, [r["final_error_median"] * 100 for r in rs], "o-", label=pred)
        top.set_title(f"chunk {h}")
        top.set_ylabel("success within 2 cm (%)")
        top.set_ylim(0, 100)
        top.legend()
        bottom.axhline(SUCCESS_M * 100, color="grey", lw=0.8, ls="--")
        bottom.set_yscale("log")
        bottom.set_xlabel("action dimension (joints)")
        bottom.set_ylabel("median final error, worst arm (cm)")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv: list[str] | None = None) -> dict[str, Any]:
    args = build_parser().parse_args(argv)
    if args.quick:
        args.arms, args.chunks, args.predictions = [1, 2], [8], ["action", "velocity"]
        args.train_episodes, args.test_episodes, args.episode_steps = 8, 4, 12
        args.steps, args.batch_size = 3, 16
    started = start(args)
    for flag in ("train_episodes", "test_episodes", "episode_steps", "steps", "inference_steps"):
        if getattr(args, flag) < 1:
            raise ValueError(f"--{flag.replace('_', '-')} must be >= 1; got {getattr(args, flag)}")
    if min(args.arms) < 1 or min(args.chunks) < 1:
        raise ValueError(f"--arms and --chunks must be >= 1; got {args.arms}, {args.chunks}")
    keys = (
        "train_episodes",
        "test_episodes",
        "episode_steps",
        "steps",
        "lr",
        "batch_size",
        "inference_steps",
    )
    protocol = {k: getattr(args, k) for k in keys}
    runs = []
    for arms in args.arms:
        for horizon in args.chunks:
            for pred in args.predictions:
                config = {**protocol, "arms": arms, "prediction": pred, "chunk": horizon}
                result = unit(
                    args.out,
                    f"arms{arms}_{pred}_h{horizon}",
                    config,
                    lambda a=arms, p=pred, h=horizon: run(args, a, p, h),
                )
                runs.append({"arms": arms, "prediction": pred, "chunk": horizon, **result})
    results = {"runs": runs}
    return finish(
        "kinematics_dims",
        args,
        argv,
        results,
        table=format_table(results),
        started=started,
        plot=plot,
    )


if __name__ == "__main__":
    main()
