"""Offline closed-loop simulation: the truth plant at its own step, the controller at the loop rate.

The plant (``firmware_sim.plant.advance``, the emulator's own step function)
runs at ``plant.step_s`` (10 kHz by default); the controller object is the one
the real-time loop uses, stepped once per control period with the quantized
(and optionally noisy) encoder reading of that instant. A command computed at
t_k reaches the drives at t_k + ``loop.command_delay_s``, to the plant step.
Load-torque events take effect at the first control period at or after their
time. The run is deterministic for a given scenario and seed.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from dadhil.config import Scenario
from dadhil.control.controller import Controller, build_controller
from dadhil.control.metrics import scenario_metrics
from dadhil.protocol.encoder import quantize
from firmware_sim.plant import PeriodStepper, S, advance, initial_state, plant_params

FloatArray = NDArray[Any]


@dataclass
class SimResult:
    scenario: Scenario
    t: FloatArray
    theta: FloatArray  # true load angle at each sample
    reference: FloatArray
    error: FloatArray  # theta - r (truth)
    u: FloatArray  # net command, N m motor side
    tau1: FloatArray
    tau2: FloatArray
    disturbance: FloatArray  # observer's d estimate (0 without one)
    gap_crossings: tuple[int, int]
    wall_s: float
    metrics: dict[str, Any] = field(default_factory=dict)

    @property
    def realtime_factor(self) -> float:
        return self.scenario.duration_s / self.wall_s if self.wall_s > 0 else float("inf")

    def summary(self) -> dict[str, Any]:
        c = self.scenario.controller
        return {
            "scenario": self.scenario.name,
            "drive": c.drive,
            "observer": c.observer if c.law == "regulator" else "none",
            "law": c.law,
            **self.metrics,
            "gap_crossings_per_mesh": list(self.gap_crossings),
            "realtime_factor": self.realtime_factor,
            "duration_s": self.scenario.duration_s,
            "seed": self.scenario.seed,
        }


def load_torque_schedule(scenario: Scenario, t: FloatArray) -> FloatArray:
    """External load torque (load side, N m) at each sample time."""
    return np.array([scenario.load_torque_nm(float(tk)) for tk in t])


def simulate(
    scenario: Scenario,
    controller: Controller | None = None,
    progress: Callable[[float], None] | None = None,
) -> SimResult:
    """Run the scenario's closed loop and return the sampled trajectory and metrics."""
    ctrl = controller if controller is not None else build_controller(scenario)
    ctrl.reset()
    period = scenario.period_s
    n = round(scenario.duration_s / period)
    params = plant_params(scenario.plant, scenario.drive)
    x = initial_state(scenario.plant, scenario.drive, scenario.preload_nm)
    advance(x.copy(), params, 0.0, 0.0, 0.0, 1)  # compile (or load the cache) before timing

    t = np.arange(n) * period
    load = load_torque_schedule(scenario, t)
    cpr = scenario.encoder.counts_per_rev
    noise_sd = scenario.encoder.noise_rad
    rng = np.random.default_rng(scenario.seed)
    noise = rng.normal(0.0, noise_sd, n) if noise_sd > 0 else np.zeros(n)
    # Python lists: appending a float is cheaper than a numpy item assignment.
    theta_l: list[float] = []
    u_l: list[float] = []
    tau1_l: list[float] = []
    tau2_l: list[float] = []
    dist_l: list[float] = []
    stepper = PeriodStepper(x, params, period, scenario.loop.command_delay_s)
    step_period = stepper.period
    tick = max(1, n // 100)
    step = ctrl.step
    start = time.perf_counter()
    for k in range(n):
        th = x[0]
        cmd1, cmd2 = step(k * period, quantize(th + noise[k], cpr))
        step_period(cmd1, cmd2, load[k])
        theta_l.append(th)
        u_l.append(ctrl.u)
        tau1_l.append(cmd1)
        tau2_l.append(cmd2)
        dist_l.append(ctrl.disturbance)
        if progress is not None and k % tick == 0:
            progress(k / n)
    wall = time.perf_counter() - start
    if progress is not None:
        progress(1.0)
    theta = np.array(theta_l)
    ref = np.array([ctrl.reference(tk)[0] for tk in t])
    u = np.array(u_l)
    tau1 = np.array(tau1_l)
    tau2 = np.array(tau2_l)
    dist = np.array(dist_l)
    err = theta - ref
    crossings = (int(x[S.CROSS1]), int(x[S.CROSS2]))
    result = SimResult(
        scenario=scenario,
        t=t,
        theta=theta,
        reference=ref,
        error=err,
        u=u,
        tau1=tau1,
        tau2=tau2,
        disturbance=dist,
        gap_crossings=crossings,
        wall_s=wall,
    )
    result.metrics = scenario_metrics(scenario, t, err, gap_crossings=sum(crossings))
    return result
