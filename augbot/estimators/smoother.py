"""``ekf_smoothed``: the EKF's best estimate in hindsight, a Rauch–Tung–Striebel smoother.

It runs its own copy of the ``ekf`` (the same ``[estimators.ekf]`` settings, so the same motion
model and forward estimates) and traces every prediction: the transition Jacobian ``F``, the
predicted state and covariance, and the filtered ones after the updates at that time. At the end
of the input it runs backwards over each filter's trace,

    C_k = P_k|k F_k+1ᵀ P_k+1|k⁻¹,  x_k|N = x_k|k + C_k (x_k+1|N − x_k+1|k),
    P_k|N = P_k|k + C_k (P_k+1|N − P_k+1|k) C_kᵀ,

and publishes an estimate at every UWB frame where the ``ekf`` published one, with the smoothed
covariance. A filter the EKF restarted is smoothed on its own (nothing is carried across a
restart). So it uses every range before and after each moment: offline only — sim and replay,
never the robot (its estimates all arrive when the input ends).
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import replace

import numpy as np

from augbot.config import SmootherConfig
from augbot.estimators import Common, Estimator
from augbot.estimators.ekf import Ekf
from augbot.estimators.filter_bank import Step
from augbot.messages import Estimate, Message, Point, UwbFrame
from augbot.topics import IMU, UWB

NAME = "ekf_smoothed"


class EkfSmoothed(Estimator):
    """A forward EKF whose trace is smoothed backwards when the input ends."""

    name = NAME
    inputs = (UWB, IMU)
    holds_back = True

    def __init__(self, settings: SmootherConfig, common: Common) -> None:
        self.forward = Ekf(common.ekf, common)
        self.forward.name = NAME  # its log lines (its estimates stay its own, unpublished)
        self.bank = self.forward.bank
        self.bank.traces = {}
        self.height = common.tag_height_m
        self.has_heading = bool(self.bank.angles)
        #: Inputs that gave no smoothed estimate, by reason: the forward filter's own.
        self.rejected: Counter[str] = self.forward.rejected

    def update(self, message: Message) -> list[Estimate]:
        """Filter forwards; note which step each published estimate belongs to."""
        for estimate in self.forward.update(message):
            f = self.bank.current(estimate.tag_id)
            if isinstance(message, UwbFrame) and f is not None and f.trace:
                step = f.trace[-1]
                step.published = [*(step.published or []), estimate]
        return []

    def finish(self) -> list[Estimate]:
        """Smooth every traced filter; its estimates, in time order per tag."""
        self.bank.close_all()
        out: list[Estimate] = []
        for traces in (self.bank.traces or {}).values():
            for trace in traces:
                out += self._smoothed(trace)
        out.sort(key=lambda e: e.stamp_ns)
        self.bank.traces = {}
        return out

    def _smoothed(self, trace: list[Step]) -> list[Estimate]:
        steps = [s for s in trace if s.state is not None and s.cov is not None]
        if len(steps) != len(trace) or not trace:
            return []
        angles = list(self.bank.angles)
        x = np.array([s.state for s in steps])
        p = np.array([s.cov for s in steps])
        smoothed: list[tuple[np.ndarray, np.ndarray]] = [(x[-1], p[-1])]
        if len(steps) > 1:
            # the gains C_k = P_k|k F_k+1ᵀ P_k+1|k⁻¹ need no smoothed value: all at once
            f = np.array([s.transition for s in steps[1:]])
            pred_x = np.array([s.predicted_state for s in steps[1:]])
            pred_p = np.array([s.predicted_cov for s in steps[1:]])
            try:
                gains = p[:-1] @ np.transpose(f, (0, 2, 1)) @ np.linalg.inv(pred_p)
            except np.linalg.LinAlgError:
                return []
            xs, ps = x[-1], p[-1]
            for k in range(len(steps) - 2, -1, -1):
                c = gains[k]
                dx = xs - pred_x[k]
                for i in angles:
                    dx[i] = math.remainder(dx[i], math.tau)
                xs = x[k] + c @ dx
                for i in angles:
                    xs[i] = math.remainder(xs[i], math.tau)
                ps = p[k] + c @ (ps - pred_p[k]) @ c.T
                smoothed.append((xs, ps))
        smoothed.reverse()
        out: list[Estimate] = []
        for step, (state, cov) in zip(steps, smoothed, strict=True):
            if not step.published or not np.all(np.isfinite(state)):
                continue
            index = self.bank.position_index
            block = [[float(cov[i, j]) for j in index] for i in index]
            covariance: tuple[float, ...]
            if len(index) == 3:
                position = Point(float(state[0]), float(state[1]), float(state[index[2]]))
                covariance = tuple(v for row in block for v in row)
            else:
                position = Point(float(state[0]), float(state[1]), self.height)
                (a, b), (c, d) = block
                covariance = (a, b, 0.0, c, d, 0.0, 0.0, 0.0, 0.0)
            yaw = float(state[angles[0]]) if self.has_heading else None
            out.extend(
                replace(f, estimator=NAME, position=position, covariance=covariance, yaw_rad=yaw)
                for f in step.published
            )
        return out
