"""The pick-and-place policy: a pick head and a place head built from one FCN template.

``PickPlacePolicy`` is registered as ``pick_place`` in the ``policies`` registry. The ``streams``
spec is the template used by every FCN of both heads (pick, place key, place query); the heads
build their FCNs from it with their own output fusion and channel count.

The heads are checked by what their classes declare, not by their registered names: ``kind``
(``"pick"`` or ``"place"``) must match the slot, and ``goal_image`` must be true exactly when
``goal`` is ``image``.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Annotated, Any, Literal

import numpy as np
import torch
from torch import nn

from cliport import geometry
from cliport.registry import HEADS, POLICIES, TEXT_ENCODERS, Child, SpecError, join_path

GoalKind = Literal["language", "image", "none"]


@dataclass
class Action:
    """One pick-and-place action predicted by a policy.

    Pixels are (u, v) = (row, column) of the 320x160 heightmap; angles are the policy's discrete
    rotations in radians (the place angle relative to the pick, as in training); poses are world
    ``[x, y, z, yaw]`` with z read from the heightmap at the pixel.
    """

    pick: tuple[int, int]
    pick_theta: float
    place: tuple[int, int]
    place_theta: float
    pick_pose: np.ndarray
    place_pose: np.ndarray
    heatmaps: dict[str, np.ndarray] | None = field(default=None, repr=False)

    def env_action(self) -> dict[str, np.ndarray]:
        """The simulator's action dict."""
        return {"pick": self.pick_pose.astype(np.float32), "place": self.place_pose.astype(np.float32)}


def _find_types(node: Any, path: str = "") -> list[tuple[str, str, dict]]:
    """All (path, type, node) of typed nodes below ``node``."""
    found = []
    if isinstance(node, dict):
        if "type" in node:
            found.append((path, node["type"], node))
        for key, value in node.items():
            found.extend(_find_types(value, join_path(path, key)))
    return found


def _as_image_batch(observation, device) -> torch.Tensor:
    """Env observation dict, or a [6,H,W]/[B,6,H,W] array or tensor (the policy image,
    :func:`cliport.geometry.policy_image`) -> [B,6,H,W] float. Channels-last arrays
    ([H,W,6], the original code's layout) are accepted too."""
    if isinstance(observation, dict):
        observation = geometry.policy_image(observation["color"], observation["height"])
    if isinstance(observation, np.ndarray):
        if observation.ndim in (3, 4) and observation.shape[-1] == 6 and observation.shape[-3] != 6:
            observation = np.moveaxis(observation, -1, -3)
        observation = torch.from_numpy(np.ascontiguousarray(observation, dtype=np.float32))
    image = observation.to(device=device, dtype=torch.float32)
    if image.dim() == 3:
        image = image.unsqueeze(0)
    if image.dim() != 4 or image.shape[1] != 6:
        raise ValueError(f"expected an observation of shape [B, 6, H, W] or [6, H, W], got {tuple(image.shape)}")
    return image


@POLICIES.register("pick_place")
class PickPlacePolicy(nn.Module):
    """Pick head + place head over a shared FCN template (CLIPort, Transporter and variants)."""

    def __init__(
        self,
        *,
        goal: GoalKind = "language",
        streams: Annotated[dict, Child("fcns")],
        pick: Annotated[dict, Child("heads")],
        place: Annotated[dict, Child("heads")],
    ):
        super().__init__()
        self.goal_kind = goal
        self.pick = HEADS.build(pick, "pick", streams=streams, in_channels=6)
        self.place = HEADS.build(place, "place", streams=streams, in_channels=6)

    # -- spec checks across components ---------------------------------------------------------
    @classmethod
    def validate_spec(cls, node: dict, path: str) -> None:
        goal = node["goal"]
        nodes = _find_types(node["streams"], join_path(path, "streams"))
        text_paths = sorted(p for p, t, _ in nodes if t in TEXT_ENCODERS)
        if goal == "language" and not text_paths:
            raise SpecError(join_path(path, "goal"), "goal is 'language' but no stream encodes language; "
                            "add a text encoder or set goal: none")
        if goal in ("none", "image") and text_paths:
            raise SpecError(text_paths[0], f"goal is {goal!r} but this stream encodes language; "
                            "remove it (null) or set goal: language")
        for head in ("pick", "place"):
            head_type = node[head]["type"]
            head_cls = HEADS.get(head_type, join_path(path, head))
            type_path = join_path(join_path(path, head), "type")
            kind = getattr(head_cls, "kind", None)
            if kind != head:
                what = f"a {kind} head" if kind else "a head class without a kind attribute"
                raise SpecError(type_path, f"the {head} slot needs a {head} head; {head_type!r} is {what}")
            image_head = bool(getattr(head_cls, "goal_image", False))
            if (goal == "image") != image_head:
                want = "an image-goal head (goal_image = True)" if goal == "image" else "a head without image goal"
                raise SpecError(type_path, f"goal is {goal!r}, which needs {want}, got {head_type!r}")
        two_stream = node["streams"]["type"] == "two_stream"
        for head in ("pick", "place"):
            if "output_fusion" not in node[head]:
                continue
            fusion = node[head]["output_fusion"]
            if two_stream and fusion is None:
                raise SpecError(join_path(join_path(path, head), "output_fusion"),
                                "a two-stream FCN needs an output fusion to combine its streams")
            if not two_stream and fusion is not None:
                raise SpecError(join_path(join_path(path, head), "output_fusion"),
                                f"{node['streams']['type']!r} has a single stream: set output_fusion to null")

    # -- training --------------------------------------------------------------------------------
    @property
    def device(self) -> torch.device:
        for tensor in self.parameters():
            return tensor.device
        for tensor in self.buffers():
            return tensor.device
        return torch.device("cpu")

    def trainable_parameters(self) -> list[nn.Parameter]:
        return [p for p in self.parameters() if p.requires_grad]

    def _goal(self, goal, batch_size: int, device):
        if self.goal_kind == "none":
            return None
        if goal is None:
            raise ValueError(f"this policy is conditioned on a {self.goal_kind} goal, but none was given")
        if self.goal_kind == "language":
            goal = [goal] if isinstance(goal, str) else list(goal)
            if len(goal) != batch_size:
                raise ValueError(f"{len(goal)} instructions for a batch of {batch_size} observations")
            return goal
        return _as_image_batch(goal, device)

    def forward(self, batch: dict) -> dict[str, torch.Tensor]:
        """The training computation: cross-entropy losses of the pick and place heads for a batch.

        ``batch`` holds ``image`` [B,6,H,W], ``goal`` (instructions, goal images or absent),
        ``pick``/``place`` pixels [B,2] and ``pick_theta``/``place_theta`` [B] in radians. Returns
        ``{"pick", "place", "total"}``. Being ``forward``, it runs under
        ``DistributedDataParallel``, ``torch.compile`` and module hooks like any other module.
        """
        device = self.device
        image = batch["image"].to(device, non_blocking=True)
        goal = self._goal(batch.get("goal"), image.shape[0], device)
        pick = batch["pick"].to(device)
        place = batch["place"].to(device)
        pick_theta = batch["pick_theta"].to(device, torch.float32)
        place_theta = batch["place_theta"].to(device, torch.float32)
        pick_loss = self.pick.loss(image, goal, pick, pick_theta)
        place_loss = self.place.loss(image, goal, place, place_theta, pivot=pick)
        return {"pick": pick_loss, "place": place_loss, "total": pick_loss + place_loss}

    def loss(self, batch: dict) -> dict[str, torch.Tensor]:
        """``self(batch)``: the losses of a training batch (see ``forward``)."""
        return self(batch)

    # -- inference -------------------------------------------------------------------------------
    @torch.no_grad()
    def act(self, observation, goal=None, *, return_heatmaps: bool = False) -> Action | list[Action]:
        """Predict pick and place for one observation (returns an Action) or a batch (a list).

        ``observation`` is the env's observation dict, a [6,320,160] or [B,6,320,160] array or
        tensor (``cliport.envs.policy_input``), or a channels-last [320,160,6] array;
        ``goal`` is an instruction (or a list of B), a goal observation, or None.
        """
        single = not (torch.is_tensor(observation) and observation.dim() == 4) and not (
            isinstance(observation, np.ndarray) and observation.ndim == 4
        )
        was_training = self.training
        self.eval()
        try:
            image = _as_image_batch(observation, self.device)
            goal_in = self._goal(goal, image.shape[0], image.device)
            pick = self.pick.predict(image, goal_in)
            place = self.place.predict(image, goal_in, pivot=pick.pixel)
        finally:
            self.train(was_training)
        # Only the heights under the two predicted pixels leave the device, not the heightmap.
        pixels = torch.stack([pick.pixel, place.pixel], 1).to(image.device)  # [B, 2 (pick, place), 2 (u, v)]
        rows = torch.arange(image.shape[0], device=image.device)[:, None]
        heights = image[rows, 3, pixels[..., 0], pixels[..., 1]].cpu().numpy()  # [B, 2]
        pixels = pixels.cpu().tolist()
        actions = []
        for b in range(image.shape[0]):
            p0, p1 = tuple(pixels[b][0]), tuple(pixels[b][1])
            t0, t1 = float(pick.theta[b]), float(place.theta[b])
            # The place angle is relative to the pick (B.5).
            pick_pose = geometry.pixel_pose(p0, heights[b, 0], t0)
            place_pose = geometry.pixel_pose(p1, heights[b, 1], t0 + t1)
            maps = None
            if return_heatmaps:
                maps = {"pick": pick.heatmap[b].float().cpu().numpy(), "place": place.heatmap[b].float().cpu().numpy()}
            actions.append(Action(p0, t0, p1, t1, pick_pose, place_pose, maps))
        return actions[0] if single else actions

    def extra_repr(self) -> str:
        return f"goal={self.goal_kind!r}"
