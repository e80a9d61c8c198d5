"""numpy <-> protobuf for the bridge messages, validating what arrives (errors name the field)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np

from ._proto import bridge_pb2 as pb


class WireError(ValueError):
    """A message that does not match the agreed shapes; the text names the field."""


@dataclass
class Camera:
    name: str
    width: int
    height: int


@dataclass
class EnvSpec:
    name: str
    action_low: Sequence[float]
    action_high: Sequence[float]
    proprio_dim: int
    cameras: List[Camera]
    phase_names: List[str]
    critical_phases: List[str]
    control_hz: float
    max_steps: int

    @property
    def action_dim(self) -> int:
        return len(self.action_low)

    def to_pb(self) -> pb.EnvSpec:
        return pb.EnvSpec(
            name=self.name,
            action_dim=self.action_dim,
            action_low=list(map(float, self.action_low)),
            action_high=list(map(float, self.action_high)),
            proprio_dim=self.proprio_dim,
            cameras=[pb.CameraSpec(name=c.name, width=c.width, height=c.height) for c in self.cameras],
            phase_names=self.phase_names,
            critical_phases=self.critical_phases,
            control_hz=self.control_hz,
            max_steps=self.max_steps,
        )


@dataclass
class Obs:
    """One observation: frames in camera order (HWC uint8), proprio, instruction, step index."""

    t: int
    images: List[Tuple[str, np.ndarray]]
    proprio: np.ndarray
    instruction: str


@dataclass
class Info:
    privileged_phase: Optional[int] = None
    picked: bool = False
    at_fixture: bool = False
    inserted: bool = False
    success: bool = False
    state: Optional[Sequence[float]] = None
    action_clamped: bool = False


def image_to_pb(name: str, img: np.ndarray) -> pb.Image:
    if img.dtype != np.uint8 or img.ndim != 3:
        raise WireError(f"image {name!r} must be uint8 HWC, got {img.dtype} with shape {img.shape}")
    h, w, c = img.shape
    return pb.Image(name=name, height=h, width=w, channels=c, data=np.ascontiguousarray(img).tobytes())


def image_from_pb(m: pb.Image, where: str) -> np.ndarray:
    want = m.height * m.width * m.channels
    if len(m.data) != want:
        raise WireError(f"{where} ({m.name}) has {len(m.data)} bytes, {m.height}x{m.width}x{m.channels} needs {want}")
    return np.frombuffer(m.data, dtype=np.uint8).reshape(m.height, m.width, m.channels)


def obs_to_pb(o: Obs) -> pb.Observation:
    return pb.Observation(
        t=o.t,
        images=[image_to_pb(n, i) for n, i in o.images],
        proprio=np.asarray(o.proprio, dtype=np.float32).tolist(),
        instruction=o.instruction,
    )


def obs_from_pb(m: pb.Observation, cameras: Sequence[Camera], state_dim: int) -> Obs:
    """Decode and check against the expected cameras (names, order, sizes) and state dimension."""
    if len(m.images) != len(cameras):
        raise WireError(
            f"observation.images has {len(m.images)} frames, expected {len(cameras)} "
            f"({', '.join(c.name for c in cameras)})"
        )
    images = []
    for i, (img, cam) in enumerate(zip(m.images, cameras)):
        if img.name != cam.name:
            raise WireError(f"observation.images[{i}] is {img.name!r}, expected {cam.name!r}")
        if (img.height, img.width, img.channels) != (cam.height, cam.width, 3):
            raise WireError(
                f"observation.images[{i}] ({img.name}) is {img.height}x{img.width}x{img.channels}, "
                f"expected {cam.height}x{cam.width}x3"
            )
        images.append((img.name, image_from_pb(img, f"observation.images[{i}]")))
    proprio = np.asarray(m.proprio, dtype=np.float32)
    if proprio.shape != (state_dim,):
        raise WireError(f"observation.proprio has {proprio.size} values, expected {state_dim}")
    if not np.all(np.isfinite(proprio)):
        raise WireError(f"observation.proprio[{int(np.argmin(np.isfinite(proprio)))}] is not finite")
    return Obs(t=m.t, images=images, proprio=proprio, instruction=m.instruction)


def info_to_pb(i: Info) -> pb.StepInfo:
    m = pb.StepInfo(
        stages=pb.StageFlags(picked=bool(i.picked), at_fixture=bool(i.at_fixture), inserted=bool(i.inserted),
                             success=bool(i.success)),
        state=[] if i.state is None else list(map(float, i.state)),
        has_state=i.state is not None,
        action_clamped=bool(i.action_clamped),
    )
    if i.privileged_phase is not None:
        m.privileged_phase = int(i.privileged_phase)
    return m


@dataclass
class ResetOptions:
    task: Optional[str] = None
    protocol: Optional[str] = None
    entry_state: Optional[str] = None
    init_state: Optional[List[float]] = None
    extra: Dict[str, str] = field(default_factory=dict)


def reset_options_from_pb(m: pb.ResetOptions) -> ResetOptions:
    return ResetOptions(
        task=m.task if m.HasField("task") else None,
        protocol=m.protocol if m.HasField("protocol") else None,
        entry_state=m.entry_state if m.HasField("entry_state") else None,
        init_state=list(m.init_state) if m.has_init_state else None,
        extra=dict(m.extra),
    )
