"""The ``sim`` driver: the simulated transducer stepped once per tick (the default)."""

from __future__ import annotations

from typing import Any, Mapping

from phaser_ros.core.transducer import PRESETS, make_transducer

from .base import Driver, Sample

__all__ = ["SimDriver"]


class SimDriver(Driver):
    """Step a :mod:`phaser_ros.core.transducer` preset once per :meth:`exchange`.

    The plant is discretised at the node's rate, so one exchange is one
    sample: ``displacement = plant.step(command)``, returned at once (never
    None). ``reset`` puts the Preisach memory back to its initial state.
    Commands beyond the preset's driver limit are passed on: the plant
    saturates physically, as an amplifier would.
    """

    name = "sim"
    PARAMETERS = ()

    def __init__(self, params: Mapping[str, Any] | None = None, **kwargs) -> None:
        super().__init__(params or {}, **kwargs)
        if self.preset not in PRESETS:
            raise ValueError(f"unknown preset {self.preset!r}; presets: {', '.join(sorted(PRESETS))}")
        self.info = PRESETS[self.preset]
        self.plant = make_transducer(self.preset, fs_hz=self.rate_hz, noise_std=self.noise_std,
                                     seed=self.seed)

    @property
    def command_limits(self) -> tuple[float, float]:
        lim = self.info.command_limit
        return (-lim, lim)

    def exchange(self, command: float) -> Sample:
        return Sample(command, self.plant.step(command))

    def reset(self, command: float) -> bool:
        self.plant.reset(command)
        return True

    def status(self) -> dict[str, Any]:
        return {"Driver": "sim", "Preset": self.preset}
