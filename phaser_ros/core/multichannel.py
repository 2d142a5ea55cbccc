"""Several closed loops stepped in one cycle: one supervisor and one controller per channel.

The multi-channel controller node (:mod:`phaser_ros.nodes.multi_controller`)
runs one :class:`~phaser_ros.core.supervisor.LoopSupervisor` around one
:class:`~phaser_ros.core.control.PhaserController` per channel, each built
from its own :class:`~phaser_ros.core.design.ControllerConfig`. A channel's
command depends on its own reference and feedback and times only, so it is
the command the single-channel controller computes from the same inputs
(the tests replay one recorded sequence through both and compare to 1e-12).

Examples
--------
>>> from phaser_ros.core.design import ControllerConfig
>>> loops = ChannelLoops.from_configs(
...     [ControllerConfig(rate_hz=1000.0, mode="gain_only", loop_gain=2.0)] * 2,
...     safe_command=[0.0, 0.0], displacement_timeout_s=[0.05, 0.05], t_start=0.0)
>>> [round(u, 6) for u in loops.cycle(0.001, [0.1, 0.2], [0.0, 0.0], [0.0, 0.0], [0.001, 0.001])]
[0.2, 0.4]
"""

from __future__ import annotations

import copy
from typing import Any, Sequence

from .design import ControllerConfig, make_controller
from .supervisor import LoopSupervisor

__all__ = ["ChannelLoops", "design_channels", "check_length"]


def check_length(values: Sequence[float], n: int, what: str = "values") -> None:
    """Refuse ``values`` unless it holds exactly ``n`` entries (one per channel).

    Raises
    ------
    ValueError
        The length differs (the message gives both).
    """
    if len(values) != n:
        raise ValueError(f"{what}: {len(values)} values for {n} channels")


def design_channels(configs: Sequence[ControllerConfig], design=make_controller) -> list[Any]:
    """One controller per configuration; equal configurations are designed once.

    A lead-phaser design takes seconds; channels with the same
    configuration get independent deep copies of one design (same
    coefficients, own state).

    Parameters
    ----------
    configs : sequence of ControllerConfig
    design : callable(ControllerConfig) -> controller
        The design function (default :func:`~phaser_ros.core.design.make_controller`).

    Returns
    -------
    list
        The controllers, in the order of ``configs``.
    """
    made: list[tuple[ControllerConfig, Any]] = []
    out = []
    for c in configs:
        for c2, ctrl in made:
            if c2 == c:
                out.append(copy.deepcopy(ctrl))
                break
        else:
            ctrl = design(c)
            made.append((c, ctrl))
            out.append(copy.deepcopy(ctrl))
    return out


class ChannelLoops:
    """The per-channel supervisors, stepped together (see the module docstring).

    Parameters
    ----------
    supervisors : sequence of LoopSupervisor
        One per channel, in channel order.
    """

    def __init__(self, supervisors: Sequence[LoopSupervisor]) -> None:
        if not supervisors:
            raise ValueError("ChannelLoops needs at least one channel")
        self.supervisors = list(supervisors)
        self.n = len(self.supervisors)
        self.commands = [s.command for s in self.supervisors]

    @classmethod
    def from_configs(cls, configs: Sequence[ControllerConfig], *, safe_command: Sequence[float],
                     displacement_timeout_s: Sequence[float], t_start: float,
                     enabled: bool = True, **supervisor: Sequence[Any]) -> "ChannelLoops":
        """Design each channel's controller and wrap it in its supervisor.

        ``supervisor``: further :class:`LoopSupervisor` keyword arguments, one
        value per channel (``stale_hold_s=[...]``, ``reference_timeout_s=[...]``).
        """
        n = len(configs)
        for name, seq in (("safe_command", safe_command),
                          ("displacement_timeout_s", displacement_timeout_s), *supervisor.items()):
            check_length(seq, n, name)
        ctrls = design_channels(configs)
        sups = [LoopSupervisor(ctrls[i], safe_command=safe_command[i],
                               displacement_timeout_s=displacement_timeout_s[i],
                               t_start=t_start, enabled=enabled,
                               **{k: v[i] for k, v in supervisor.items()})
                for i in range(n)]
        return cls(sups)

    def cycle(self, t: float, r: Sequence[float], r_t: Sequence[float], y: Sequence[float],
              y_t: Sequence[float]) -> list[float]:
        """Every channel's command for the cycle starting at ``t`` (s).

        Parameters
        ----------
        t : float
            Start of the cycle (s).
        r, r_t : sequence of float
            Per channel: the latest accepted reference (output units) and its
            arrival time (s, -inf if none).
        y, y_t : sequence of float
            Per channel: the latest feedback (output units) and its arrival time (s).

        Returns
        -------
        list of float
            The commands (input units), also in :attr:`commands`.
        """
        sups = self.supervisors
        out = self.commands
        for i in range(self.n):
            out[i] = sups[i].cycle(t, r[i], r_t[i], y[i], y_t[i])
        return out
