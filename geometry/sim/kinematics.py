"""Robot kinematics over a URDF: batched FK of action chunks, Jacobians, limits, IK, diagnostics.

Glossary: B batch, H chunk steps, dof joints, ``...`` any leading shape, ``T [..., 4, 4]`` a
homogeneous end-effector pose in the robot's base frame, ``J [..., 6, dof]`` the geometric
Jacobian (rows: linear velocity ``x, y, z``, then angular velocity, both in the base frame, at
the end link's origin).

:class:`RobotKinematics` wraps a pytorch-kinematics serial chain from the root to one end link:

- ``fk(q [..., dof]) -> T [..., 4, 4]`` (a chunk ``[B, H, dof] -> [B, H, 4, 4]``);
- ``jacobian(q [..., dof]) -> J [..., 6, dof]``;
- ``lower, upper [dof]``, ``clamp``, ``limit_violation``;
- ``ik(goal [..., 4, 4]) -> IKResult``: batched damped least squares with restarts;
- ``chunk_diagnostics(q [B, H, dof]) -> ChunkDiagnostics``: end-effector path length, jerk,
  joint-limit violations per chunk.

pytorch-kinematics and pybullet (for its bundled Franka Panda URDF) are the ``kinematics``
extra (``pip install 'aml-g3t[kinematics]'``), imported when a robot is loaded.
"""

from __future__ import annotations

import contextlib
import io
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from einops import rearrange
from torch import Tensor

from geometry.layers.shapes import check_shape

__all__ = [
    "ChunkDiagnostics",
    "IKResult",
    "RobotKinematics",
    "panda_urdf_path",
    "rotation_error",
]

KINEMATICS_INSTALL = "install the kinematics extra: pip install 'aml-g3t[kinematics]'"


def _pk() -> Any:
    try:
        import pytorch_kinematics
    except ImportError as e:  # pragma: no cover - depends on the environment
        raise ImportError(
            f"geometry.sim.kinematics needs pytorch-kinematics: {KINEMATICS_INSTALL}"
        ) from e
    return pytorch_kinematics


def panda_urdf_path() -> Path:
    """The Franka Panda URDF that ships in PyPI ``pybullet``'s ``pybullet_data``."""
    try:
        import pybullet_data
    except ImportError as e:
        raise ImportError(f"the Franka Panda URDF comes with pybullet: {KINEMATICS_INSTALL}") from e
    path = Path(pybullet_data.getDataPath()) / "franka_panda" / "panda.urdf"
    if not path.exists():  # pragma: no cover - a broken install
        raise FileNotFoundError(f"{path} is missing from pybullet_data")
    return path


def _skew_log(r: Tensor) -> Tensor:
    """Rotation matrices ``[..., 3, 3]`` -> rotation vectors ``[..., 3]`` (axis times angle)."""
    return _pk().transforms.matrix_to_axis_angle(r)


def rotation_error(r_goal: Tensor, r: Tensor) -> Tensor:
    """The rotation vector ``[..., 3]`` of ``r_goal @ r^T``: the turn from ``r`` to ``r_goal``.

    Both are ``[..., 3, 3]`` rotations in the base frame; the result is in the base frame too.
    """
    return _skew_log(r_goal @ r.transpose(-1, -2))


@dataclass
class IKResult:
    """What :meth:`RobotKinematics.ik` returns.

    Attributes:
        q: ``[..., dof]`` the best solution found per goal (within the joint limits).
        converged: ``[...]`` bool, both errors under their tolerances.
        position_error: ``[...]`` metres.
        rotation_error: ``[...]`` radians.
    """

    q: Tensor
    converged: Tensor
    position_error: Tensor
    rotation_error: Tensor


@dataclass
class ChunkDiagnostics:
    """Per-chunk statistics of joint-space action chunks ``[B, H, dof]``.

    Attributes:
        path_length: ``[B]`` end-effector path length, ``sum_t ||p_{t+1} - p_t||`` (metres).
        joint_jerk: ``[B]`` RMS over steps of ``||q'''||`` with ``q''' = Δ³q / dt³`` (NaN if
            ``H < 4``).
        ee_jerk: ``[B]`` the same for the end-effector position (m/s³).
        limit_violations: ``[B]`` int, entries ``(t, joint)`` outside the limits.
        max_violation: ``[B]`` the largest distance outside a limit (radians or metres; 0 if
            none).
    """

    path_length: Tensor
    joint_jerk: Tensor
    ee_jerk: Tensor
    limit_violations: Tensor
    max_violation: Tensor

    def summary(self) -> dict[str, float]:
        """Means over the batch (``limit_violations``: the share of chunks with any)."""
        return {
            "path_length": self.path_length.mean().item(),
            "joint_jerk": self.joint_jerk.mean().item(),
            "ee_jerk": self.ee_jerk.mean().item(),
            "violating_chunks": (self.limit_violations > 0).float().mean().item(),
            "max_violation": self.max_violation.max().item(),
        }


def _rms_jerk(x: Tensor, dt: float) -> Tensor:
    """``x [B, H, d]`` -> ``[B]`` RMS norm of the third finite difference over ``dt^3``."""
    if x.shape[1] < 4:
        return torch.full(x.shape[:1], float("nan"), dtype=x.dtype, device=x.device)
    d3 = torch.diff(x, n=3, dim=1) / dt**3
    return d3.norm(dim=-1).pow(2).mean(dim=1).sqrt()


class RobotKinematics:
    """Kinematics of one serial chain of a URDF, batched over any leading shape.

    Args:
        urdf: a path to a URDF file, or the URDF's XML text (a string holding ``<robot``).
        end_link: the chain's last link (the end effector).
        root_link: the chain's first link (default: the URDF's root).
        dtype: float dtype of the chain and of the results.
        device: torch device.

    Example:
        >>> import torch
        >>> robot = RobotKinematics.panda()
        >>> robot.fk(torch.zeros(2, 8, 7)).shape
        torch.Size([2, 8, 4, 4])
    """

    def __init__(
        self,
        urdf: str | os.PathLike,
        *,
        end_link: str,
        root_link: str | None = None,
        dtype: torch.dtype = torch.float32,
        device: str | torch.device = "cpu",
    ) -> None:
        pk = _pk()
        if isinstance(urdf, str) and "<robot" in urdf:
            data, self.source = urdf.encode(), "<urdf string>"
        else:
            data, self.source = Path(urdf).read_bytes(), str(urdf)
        # the URDF parser writes a line per tag it does not model (materials, contacts)
        with contextlib.redirect_stderr(io.StringIO()):
            args = (data, end_link) if root_link is None else (data, end_link, root_link)
            chain = pk.build_serial_chain_from_urdf(*args)
        self.chain = chain.to(dtype=dtype, device=device)
        self.dtype, self.device = dtype, torch.device(device)
        self.end_link, self.root_link = end_link, root_link
        self.joint_names: list[str] = list(self.chain.get_joint_parameter_names())
        self.dof = len(self.joint_names)
        lo, hi = self.chain.get_joint_limits()
        self.lower = torch.as_tensor(lo, dtype=dtype, device=device)
        self.upper = torch.as_tensor(hi, dtype=dtype, device=device)

    @classmethod
    def panda(cls, *, end_link: str = "panda_hand", **kwargs: Any) -> RobotKinematics:
        """The Franka Panda of ``pybullet_data`` (7 DoF to ``panda_hand``)."""
        return cls(panda_urdf_path(), end_link=end_link, **kwargs)

    def __repr__(self) -> str:
        return (
            f"RobotKinematics({self.source!r}, end_link={self.end_link!r}, dof={self.dof}, "
            f"dtype={self.dtype})"
        )

    # ------------------------------------------------------------------ limits

    @property
    def joint_limits(self) -> tuple[Tensor, Tensor]:
        """``(lower [dof], upper [dof])``."""
        return self.lower, self.upper

    def clamp(self, q: Tensor) -> Tensor:
        """``q [..., dof]`` clamped into the joint limits."""
        self._check_q(q)
        return torch.maximum(torch.minimum(q, self.upper.to(q)), self.lower.to(q))

    def limit_violation(self, q: Tensor) -> Tensor:
        """``[..., dof]`` how far each joint lies outside its limits (0 inside)."""
        self._check_q(q)
        lo, hi = self.lower.to(q), self.upper.to(q)
        return torch.clamp(lo - q, min=0) + torch.clamp(q - hi, min=0)

    # ------------------------------------------------------------------ FK / Jacobian

    def _check_q(self, q: Tensor) -> None:
        if not isinstance(q, Tensor) or q.ndim < 1:
            raise ValueError(f"q must be a tensor [..., {self.dof}]; got {type(q)}")
        check_shape("q", q, (*([None] * (q.ndim - 1)), self.dof))

    def fk(self, q: Tensor) -> Tensor:
        """Forward kinematics of the end link.

        Args:
            q: ``[..., dof]`` joint positions (a chunk ``[B, H, dof]``).

        Returns:
            ``[..., 4, 4]`` end-effector poses in the base frame, in ``q``'s dtype.
        """
        self._check_q(q)
        flat = rearrange(q, "... d -> (...) d").to(dtype=self.dtype, device=self.device)
        m = self.chain.forward_kinematics(flat).get_matrix()
        return m.reshape(*q.shape[:-1], 4, 4).to(q.dtype)

    def jacobian(self, q: Tensor, *, return_pose: bool = False) -> Tensor | tuple[Tensor, Tensor]:
        """Geometric Jacobian of the end link.

        Args:
            q: ``[..., dof]``.
            return_pose: also return the FK poses (computed on the way).

        Returns:
            ``J [..., 6, dof]`` (linear rows first, base frame), and with ``return_pose`` the
            poses ``[..., 4, 4]``.
        """
        self._check_q(q)
        flat = rearrange(q, "... d -> (...) d").to(dtype=self.dtype, device=self.device)
        jac, pose = self.chain.jacobian(flat, ret_eef_pose=True)
        jac = jac.reshape(*q.shape[:-1], 6, self.dof).to(q.dtype)
        if return_pose:
            return jac, pose.reshape(*q.shape[:-1], 4, 4).to(q.dtype)
        return jac

    # ------------------------------------------------------------------ IK

    def ik(
        self,
        goal: Tensor,
        *,
        q0: Tensor | None = None,
        num_restarts: int = 8,
        max_iters: int = 100,
        position_tol: float = 1e-4,
        rotation_tol: float = 1e-3,
        damping: float = 1e-2,
        rotation_weight: float = 1.0,
        max_step: float = 0.3,
        generator: torch.Generator | None = None,
    ) -> IKResult:
        """Batched inverse kinematics by damped least squares with random restarts.

        Each iteration ``dq = J^T (J J^T + damping^2 I)^-1 e`` with ``e`` the position error
        and ``rotation_weight`` times the rotation vector of ``R_goal R^T``; the step is scaled
        to at most ``max_step`` radians per joint and ``q`` is clamped to the limits. The first
        start is ``q0`` (default: the middle of the limits), the other ``num_restarts - 1`` are
        uniform within the limits (``generator``); per goal the converged, else the lowest
        error, solution is returned.

        Args:
            goal: ``[..., 4, 4]`` end-effector poses in the base frame.
            q0: ``[..., dof]`` initial guesses.
            num_restarts: starts per goal (>= 1).
            max_iters: iterations per start.
            position_tol: convergence tolerance on the position error (metres).
            rotation_tol: convergence tolerance on the rotation error (radians).
            damping: the damping ``lambda``.
            rotation_weight: weight of the rotation error against the position (metres per
                radian).
            max_step: largest joint change per iteration (radians).
            generator: for the restarts.

        Returns:
            :class:`IKResult` over the goals' leading shape.
        """
        if not isinstance(goal, Tensor) or goal.ndim < 2:
            raise ValueError(f"goal must be a tensor [..., 4, 4]; got {type(goal)}")
        check_shape("goal", goal, (*([None] * (goal.ndim - 2)), 4, 4))
        if num_restarts < 1:
            raise ValueError(f"num_restarts must be >= 1; got {num_restarts}")
        lead = goal.shape[:-2]
        g = rearrange(goal, "... i j -> (...) i j").to(dtype=self.dtype, device=self.device)
        n, r = g.shape[0], num_restarts
        lo, hi = self.lower, self.upper
        if q0 is None:
            start = ((lo + hi) / 2).expand(n, self.dof)
        else:
            check_shape("q0", q0, (*lead, self.dof))
            start = rearrange(q0, "... d -> (...) d").to(dtype=self.dtype, device=self.device)
        rand = torch.rand(n, r - 1, self.dof, generator=generator, dtype=self.dtype)
        rand = lo + (hi - lo) * rand.to(self.device)
        q = torch.cat([start[:, None], rand], dim=1).reshape(n * r, self.dof)
        q = torch.maximum(torch.minimum(q, hi), lo)
        g = g.repeat_interleave(r, dim=0)
        eye = torch.eye(6, dtype=self.dtype, device=self.device)
        w = torch.tensor([1.0, 1.0, 1.0] + [rotation_weight] * 3, dtype=self.dtype)
        w = w.to(self.device)
        for _ in range(max_iters):
            jac, pose = self.chain.jacobian(q, ret_eef_pose=True)
            e_pos = g[:, :3, 3] - pose[:, :3, 3]
            e_rot = rotation_error(g[:, :3, :3], pose[:, :3, :3])
            done = (e_pos.norm(dim=-1) < position_tol) & (e_rot.norm(dim=-1) < rotation_tol)
            if bool(done.all()):
                break
            e = torch.cat([e_pos, e_rot], dim=-1) * w
            jw = jac * w[:, None]
            a = jw @ jw.transpose(-1, -2) + damping**2 * eye
            dq = (jw.transpose(-1, -2) @ torch.linalg.solve(a, e[..., None]))[..., 0]
            scale = torch.clamp(
                max_step / dq.abs().amax(dim=-1, keepdim=True).clamp(min=1e-12), max=1
            )
            dq = torch.where(done[:, None], torch.zeros_like(dq), dq * scale)
            q = torch.maximum(torch.minimum(q + dq, hi), lo)
        pose = self.chain.forward_kinematics(q).get_matrix()
        e_pos = (g[:, :3, 3] - pose[:, :3, 3]).norm(dim=-1)
        e_rot = rotation_error(g[:, :3, :3], pose[:, :3, :3]).norm(dim=-1)
        ok = (e_pos < position_tol) & (e_rot < rotation_tol)
        # rank: converged first, then by the combined error
        score = e_pos + rotation_weight * e_rot - ok.to(self.dtype) * 1e6
        best = score.reshape(n, r).argmin(dim=1)
        pick = torch.arange(n, device=self.device) * r + best
        return IKResult(
            q=q[pick].reshape(*lead, self.dof).to(goal.dtype),
            converged=ok[pick].reshape(lead),
            position_error=e_pos[pick].reshape(lead).to(goal.dtype),
            rotation_error=e_rot[pick].reshape(lead).to(goal.dtype),
        )

    # ------------------------------------------------------------------ diagnostics

    def chunk_diagnostics(self, q: Tensor, *, dt: float = 1.0) -> ChunkDiagnostics:
        """End-effector path length, jerk and joint-limit violations of action chunks.

        Args:
            q: ``[B, H, dof]`` joint-space chunks.
            dt: seconds between chunk steps (jerk scales with ``dt^-3``).

        Returns:
            :class:`ChunkDiagnostics` with ``[B]`` entries.
        """
        check_shape("q", q, ("B", "H", self.dof))
        pos = self.fk(q)[..., :3, 3]
        path = torch.diff(pos, dim=1).norm(dim=-1).sum(dim=1)
        viol = self.limit_violation(q)
        return ChunkDiagnostics(
            path_length=path,
            joint_jerk=_rms_jerk(q, dt),
            ee_jerk=_rms_jerk(pos, dt),
            limit_violations=(viol > 0).sum(dim=(1, 2)),
            max_violation=viol.amax(dim=(1, 2)),
        )
