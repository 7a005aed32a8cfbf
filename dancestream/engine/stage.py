"""The stage protocol: what a plugin declares and implements.

A stage never touches Dask or Zarr. The engine hands it numpy arrays and writes what it returns.

* A **frame stage** maps one frame's inputs to that frame's outputs (pure, any frame order).
  It may also be *calibrated* once per take: ``calibrate`` maps the inputs of a sample of frames
  (``calibration_frames``) to its ``static_outputs`` (e.g. the cameras' exposure gains), which
  the engine stores before any frame is computed and hands back through ``calibrated``.
* A **fold stage** is temporally dependent. ``init`` builds the model and frame 0's outputs;
  ``step`` maps (model, previous frame's outputs, this frame's inputs) to this frame's outputs.
  Everything carried from frame to frame *is* an output (stored), so a run resumes from the
  store bit-identically: there is no hidden state.

Variable keys are ``"group/var"`` (e.g. ``"hull/occupancy"``). Per-frame variables have a
leading ``frame`` dimension that is *not* listed in :class:`Var.dims`.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable, ClassVar, Mapping

import numpy as np


@dataclass(frozen=True)
class Var:
    """Declaration of one output variable.

    Parameters
    ----------
    dims : tuple of str
        Dimensions after ``frame`` (or all dimensions for static outputs). Known sizes come from
        the context: ``camera``, ``row``, ``col``, ``channel`` (3), ``x``, ``y``, ``z``,
        ``joint`` (16), ``part`` (11), ``xyz`` (3); others must be given in ``sizes``.
    dtype : str
        numpy dtype name.
    attrs : dict
        Attributes (units, CF flags, description).
    sizes : dict
        Sizes of dimensions the context does not know.
    chunks : dict
        Chunk sizes per dimension (default: the whole dimension; voxel axes default to 50).
    """

    dims: tuple[str, ...]
    dtype: str
    attrs: Mapping[str, Any] = field(default_factory=dict)
    sizes: Mapping[str, int] = field(default_factory=dict)
    chunks: Mapping[str, int] = field(default_factory=dict)


@dataclass
class Context:
    """Static facts about a take, given to every stage's ``setup``.

    Attributes
    ----------
    cameras : list of dancestream.take.calibration.Camera
    grid : dancestream.grid.Grid
    background : (C, H, W, 3) uint8 RGB
    n_frames : int
    fps : float
    joints_t0 : dict or None
        ``joint name -> (3,) ndarray`` from ``init/joints_t0.json`` when the take has one.
    """

    cameras: list
    grid: Any
    background: np.ndarray
    n_frames: int
    fps: float
    joints_t0: dict[str, np.ndarray] | None = None

    @property
    def camera_names(self) -> list[str]:
        return [c.name for c in self.cameras]

    @property
    def image_size(self) -> tuple[int, int]:
        """``(height, width)``."""
        return int(self.background.shape[1]), int(self.background.shape[2])


class Stage:
    """Common base of frame and fold stages.

    Subclasses set the class attributes and take their parameters as keyword arguments
    (the ``[stage.params]`` table of a graph file).
    """

    #: Registry name, e.g. ``"hull.carve"``.
    name: ClassVar[str] = ""
    #: Per-frame variables read (``"group/var"``), from ``frames`` or earlier stages.
    inputs: ClassVar[tuple[str, ...]] = ()
    #: Version of the algorithm; part of the fingerprint (bump it when results change).
    version: ClassVar[str] = "1"
    kind: ClassVar[str] = ""

    def __init__(self, **params: Any) -> None:
        self.params = dict(params)

    def outputs(self, ctx: Context) -> dict[str, Var]:
        """Per-frame output variables ``"group/var" -> Var``."""
        raise NotImplementedError

    def setup(self, ctx: Context) -> Any:
        """One-time, per-take precomputation (must be picklable); default: the context."""
        return ctx


class FrameStage(Stage):
    kind = "frame"

    def static_outputs(self, ctx: Context) -> dict[str, Var]:
        """Per-take variables (no frame dimension) written once by ``calibrate``; default none."""
        return {}

    def calibration_frames(self, ctx: Context) -> list[int]:
        """The frames whose inputs ``calibrate`` reads (only asked when there are static outputs)."""
        return []

    def calibrate(self, static: Any, samples: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
        """Per-take values ``{"group/var": array}`` from the inputs of the calibration frames."""
        raise NotImplementedError

    def calibrated(self, static: Any, values: dict[str, np.ndarray]) -> Any:
        """The setup result with the stored calibration ``values`` attached (default: unchanged)."""
        return static

    def compute(self, static: Any, inputs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """One frame: ``{"group/var": array}`` in, ``{"group/var": array}`` out."""
        raise NotImplementedError


class FoldStage(Stage):
    kind = "fold"

    def static_outputs(self, ctx: Context) -> dict[str, Var]:
        """Variables without a frame dimension, written once by ``init`` (e.g. ``model/*``)."""
        return {}

    def init(self, static: Any, inputs: dict[str, np.ndarray]) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
        """Frame 0: returns ``(static outputs, frame-0 outputs)``."""
        raise NotImplementedError

    def step(
        self,
        static: Any,
        model: dict[str, np.ndarray],
        prev: dict[str, np.ndarray],
        inputs: dict[str, np.ndarray],
    ) -> dict[str, np.ndarray]:
        """Frame t >= 1 from the model, frame t-1's outputs and frame t's inputs."""
        raise NotImplementedError


def calibrate_in_memory(stage: Stage, static: Any, ctx: Context, inputs_of: Callable[[int], dict[str, np.ndarray]]) -> Any:
    """A frame stage's setup calibrated on its calibration frames without a store (benches,
    scripts); ``inputs_of(frame)`` gives a frame's inputs. Other stages' setups are returned as
    they are."""
    if not isinstance(stage, FrameStage) or not stage.static_outputs(ctx):
        return static
    values = stage.calibrate(static, (inputs_of(f) for f in stage.calibration_frames(ctx)))
    return stage.calibrated(static, values)
