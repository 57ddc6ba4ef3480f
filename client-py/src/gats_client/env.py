"""``gats/RealPong-v0``: the real ALE Pong env, run by a gats server, as a gymnasium.Env."""

from __future__ import annotations

import logging
from typing import Any, SupportsFloat, cast

import gymnasium as gym
import numpy as np
import numpy.typing as npt

from . import protocol
from .connection import DEFAULT_TIMEOUT, Connection
from .errors import GatsError, InvalidAction
from .events import EventStream
from .streaming import Streamer

log = logging.getLogger(__name__)

Obs = npt.NDArray[np.uint8]


def spaces_of(created: dict[str, Any]) -> tuple[gym.spaces.Box, gym.spaces.Discrete]:
    """Gymnasium spaces from a create reply."""
    o = created["observation_space"]
    obs_space = gym.spaces.Box(
        low=int(o["low"]), high=int(o["high"]), shape=tuple(o["shape"]), dtype=np.dtype(o["dtype"])
    )
    return obs_space, gym.spaces.Discrete(int(created["action_space"]["n"]))


class RealPongEnv(gym.Env[Obs, np.int64]):
    """Real Atari Pong, emulated by the server with ``ALE/Pong-v5`` +
    ``AtariPreprocessing`` + ``FrameStackObservation`` semantics.

    Keywords: ``endpoint`` (else ``$GATS_ENDPOINT``, else ``tcp/127.0.0.1:7447``),
    ``namespace``, ``timeout`` (seconds), ``zenoh_config`` (a JSON5 file), ``stream``
    (True: resets and steps are published and answered on the session's event stream
    instead of one query each; see ``gats_client.streaming``), ``server`` (the id of the
    server to open the session on, among several: ``Connection.servers()``; by default the
    least loaded), ``render_mode``
    (``"rgb_array"`` or None), and the env options of ``protocol.ENV_OPTION_DEFAULTS``
    (``repeat_action_probability``, ``frameskip``, ``noop_max``, ``full_action_space``,
    ``max_episode_steps``, ``max_num_frames_per_episode``, ``screen_size``, ``stack_size``).
    """

    metadata: dict[str, Any] = {"render_modes": ["rgb_array"], "render_fps": 15}  # noqa: RUF012
    kind = "real"

    def __init__(
        self,
        render_mode: str | None = None,
        *,
        endpoint: str | None = None,
        namespace: str = protocol.DEFAULT_NAMESPACE,
        timeout: float = DEFAULT_TIMEOUT,
        zenoh_config: str | None = None,
        stream: bool = False,
        server: str | None = None,
        **options: Any,
    ) -> None:
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be one of {self.metadata['render_modes']} or None")
        self.render_mode = render_mode
        self.conn = Connection(endpoint, namespace, timeout, zenoh_config)
        created = self.conn.create(self.kind, protocol.env_options(**options), server=server)
        self.env_id: int = int(created["env_id"])
        self.options: dict[str, Any] = created["options"]
        self.action_meanings: list[str] = list(created["action_meanings"])
        obs_space, self.action_space = spaces_of(created)
        self.observation_space = cast(gym.spaces.Space[Obs], obs_space)
        self.metadata = {**self.metadata, "render_fps": max(1, 60 // int(self.options["frameskip"]))}
        self._closed = False
        self._stream: Streamer | None = None
        if stream:
            try:
                self._stream = Streamer(self.conn, self.env_id)
            except GatsError:
                self.close()
                raise

    def get_action_meanings(self) -> list[str]:
        """ALE names of the actions, as ale-py's ``AtariEnv.get_action_meanings``."""
        return list(self.action_meanings)

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Obs, dict[str, Any]]:
        super().reset(seed=seed)
        if options:
            raise ValueError(f"reset options are not supported by gats real envs: {options}")
        if self._stream is not None:
            r = self._stream.run(protocol.stream_op(reset=True, seed=seed))
        else:
            r = self.conn.env_request(self.env_id, "reset", protocol.reset_request(seed))
        return protocol.to_array(r["obs"]), dict(r["info"])

    def step(self, action: Any) -> tuple[Obs, SupportsFloat, bool, bool, dict[str, Any]]:
        a = np.asarray(action)
        if a.shape != () or not np.issubdtype(a.dtype, np.integer):
            raise InvalidAction(f"action must be an integer scalar, got {action!r}", "invalid_action")
        if self._stream is not None:
            r = self._stream.run(protocol.stream_op(action=int(a)))
        else:
            r = self.conn.env_request(self.env_id, "step", protocol.step_request(int(a)))
        return (
            protocol.to_array(r["obs"]),
            float(r["reward"]),
            bool(r["terminated"]),
            bool(r["truncated"]),
            dict(r["info"]),
        )

    def plan(self, depth: int = 1, **kwargs: Any) -> dict[str, Any]:
        """The server's planner from this env's current observation (see ``Connection.plan``)."""
        return self.conn.plan(env_id=self.env_id, depth=depth, **kwargs)

    def events(self, capacity: int = 1024) -> EventStream:
        """Subscribes to this session's event stream (see ``EventStream``): every reset,
        step and resync, whoever makes them, as the server answered them."""
        return EventStream(self.conn, self.env_id, capacity)

    def render(self) -> Obs | None:
        if self.render_mode != "rgb_array":
            return None
        r = self.conn.env_request(self.env_id, "render", {})
        return protocol.to_array(r["frame"])

    def close(self) -> None:
        if getattr(self, "_closed", True):
            return
        self._closed = True
        if self._stream is not None:
            self._stream.close()
        try:
            self.conn.env_request(self.env_id, "close", {})
        except GatsError as e:  # closing must not raise: the session may have expired
            log.debug("close of env %s: %s", self.env_id, e)


class DreamPongEnv(RealPongEnv):
    """Imagined Pong: the server's learned model (GDM + reward predictor) stepped as an
    environment. Reset starts from a real reset (same ``seed`` semantics as
    ``gats/RealPong-v0``); each step generates the next frame and draws the reward from
    the predicted distribution (``info["reward_probs"]`` over -1, 0, +1) with an RNG seeded
    by ``reset(seed)``, so a seed fixes the whole dream. The episode terminates when the
    model predicts it (``info["p_terminal"] > 0.5``) and is truncated after ``horizon``
    steps if that keyword is given. ``render()`` gives the dreamed 84x84 frame as RGB.
    """

    kind = "dream"


def flatten_paired(info: dict[str, Any]) -> dict[str, Any]:
    """A paired step's ``info`` as Gymnasium likes it, flat: the fields of
    ``info.paired`` (``PairedInfo``) and of its ``objects`` (``ObjectFigures``) become
    top-level keys under their wire names, ``dream_obs`` a numpy array. The Rust client
    keeps the nested ``PairedInfo``; the names are the same."""
    out = dict(info)
    paired = out.pop("paired", None)
    if paired is not None:
        paired = dict(paired)
        objects = paired.pop("objects", None) or {}
        out.update(paired)
        out.update(objects)
        out["dream_obs"] = protocol.to_array(paired["dream_obs"])
    return out


class PairedPongEnv(RealPongEnv):
    """Real Pong with the dream stepped beside it on the same actions (as SimPLe's
    side-by-side player). Observations, rewards and flags are the real env's, so any agent
    runs unchanged; ``info`` adds ``dream_obs`` (the dream's frame stack), ``dream_reward``,
    ``dream_terminated``, ``reward_probs``, ``l1`` and ``psnr`` of the newest frames,
    ``reward_agree`` and ``steps_since_sync``, and Pong's objects in the dream's newest
    frame against the real one: ``ball_px`` (ball centre distance, px of the 84x84
    frame), ``ball_agree``, ``player_px``, ``opponent_px`` (paddle rows), ``changed_l1``
    (L1 over the pixels that changed since the sync), each beside ``copy_*``, the same
    figure for copying the synced frame; ``None`` where undefined (no ball in one of the
    frames, no pixel changed). ``resync()`` restarts the dream from the current real
    frames.
    """

    kind = "paired"

    def step(self, action: Any) -> tuple[Obs, SupportsFloat, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = super().step(action)
        return obs, reward, terminated, truncated, flatten_paired(info)

    def resync(self) -> Obs:
        """The dream restarts from the real env's current frames; returns them."""
        r = self.conn.env_request(self.env_id, "resync", {})
        return protocol.to_array(r["obs"])
