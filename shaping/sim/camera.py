"""The simulated camera's errors (simulation only: the controller imports
nothing of this module; a real camera brings its own).
"""

from __future__ import annotations

import dataclasses

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.systems.framework import LeafSystem
from pydrake.systems.sensors import ImageDepth16U, ImageDepth32F


@dataclasses.dataclass(frozen=True)
class DepthNoiseParams:
    """A stereo depth camera's errors: Gaussian noise with std
    `std_at_1m` * z^2 (RealSense D435 at 848 px, 0.08 px subpixel: about
    2.6 mm at 1 m), and a fraction `dropout` of pixels returning no depth."""

    std_at_1m: float = 0.0026
    dropout: float = 0.02
    seed: int = 0


def noisy_depth(depth: np.ndarray, p: DepthNoiseParams, rng: np.random.Generator) -> np.ndarray:
    d = depth.astype(np.float32, copy=True)
    ok = np.isfinite(d) & (d > 0)
    d[ok] += (p.std_at_1m * d[ok] ** 2 * rng.standard_normal(int(ok.sum()))).astype(np.float32)
    d[ok & (rng.random(d.shape) < p.dropout)] = 0.0  # no return
    return d


class DepthNoise(LeafSystem):
    """A depth image degraded by `noisy_depth`; the noise of a frame depends
    only on the seed and the time, so a rerun is the same run.

    .. pydrake_system::

        name: DepthNoise
        input_ports:
        - depth_image
        output_ports:
        - depth_image
    """

    def __init__(self, params: DepthNoiseParams, width: int, height: int):
        super().__init__()
        self.params = params
        self._in = self.DeclareAbstractInputPort("depth_image", AbstractValue.Make(ImageDepth32F(width, height)))
        self.DeclareAbstractOutputPort("depth_image", lambda: AbstractValue.Make(ImageDepth32F(width, height)),
                                       self._calc)

    def _calc(self, context, output):
        img = self._in.Eval(context)
        d = np.array(img.data, copy=False)[:, :, 0]
        rng = np.random.default_rng([self.params.seed, int(round(context.get_time() * 1e6))])
        out = output.get_mutable_value()
        np.array(out.mutable_data, copy=False)[:, :, 0] = noisy_depth(d, self.params, rng)


class DepthInMillimetres(LeafSystem):
    """A depth image [m] as a depth camera's driver sends it: 16-bit
    millimetres, 0 where there is no return (RealSense depth scale 0.001).

    .. pydrake_system::

        name: DepthInMillimetres
        input_ports:
        - depth_image
        output_ports:
        - depth_image_16u
    """

    def __init__(self, width: int, height: int):
        super().__init__()
        self._in = self.DeclareAbstractInputPort("depth_image", AbstractValue.Make(ImageDepth32F(width, height)))
        self.DeclareAbstractOutputPort("depth_image_16u", lambda: AbstractValue.Make(ImageDepth16U(width, height)),
                                       self._calc)

    def _calc(self, context, output):
        d = np.array(self._in.Eval(context).data, copy=False)[:, :, 0]
        mm = np.where(np.isfinite(d) & (d > 0) & (d < 65.5), np.round(d * 1000.0), 0.0).astype(np.uint16)
        np.array(output.get_mutable_value().mutable_data, copy=False)[:, :, 0] = mm
