"""A ``gymnasium.vector.VectorEnv`` over many server sessions, stepped in one batched
query per step (the server runs the envs in parallel), or with ``stream=True`` by one
publication per sub-env and their event streams.

Autoreset mode is ``NEXT_STEP`` (Gymnasium's default): after a sub-env terminates or
truncates, the *next* ``step`` resets it instead of stepping it, returning the reset
observation with reward 0 and both flags False; the action given for it is ignored.
Seeds: ``reset(seed=s)`` seeds sub-env ``i`` with ``s + i``; a list gives one seed each.
"""

from __future__ import annotations

import contextlib
from typing import Any

import gymnasium as gym
import numpy as np
import numpy.typing as npt
from gymnasium.vector import AutoresetMode

from . import protocol
from .connection import DEFAULT_TIMEOUT, Connection
from .env import spaces_of
from .errors import GatsError, from_body
from .streaming import Streamer

ArrayU8 = npt.NDArray[np.uint8]


#: Info values of these exact types (not numpy scalars, not None) that every sub-env
#: reports are stacked in one ``np.array`` call.
_SCALARS = (int, float, bool)


def stack_infos(infos: list[dict[str, Any]]) -> dict[str, Any]:
    """Gymnasium's vector info layout: ``infos[key]`` holds one entry per sub-env and
    ``infos["_" + key]`` says which sub-envs have it. A key that only some sub-envs
    report (one resets while another steps) or that one reports as ``None`` is masked
    off there, its entry filled with zeros of the others' shape."""
    keys: list[str] = []
    for info in infos:
        keys.extend(k for k in info if k not in keys)
    out: dict[str, Any] = {}
    for key in keys:
        values = [info.get(key) for info in infos]
        kind = type(values[0])
        if kind in _SCALARS and all(type(v) is kind for v in values):
            # What every step reports (lives, frame numbers, return): one array at once.
            out[key] = np.array(values)
            out[f"_{key}"] = np.ones(len(infos), dtype=bool)
            continue
        mask = np.array([info.get(key) is not None for info in infos], dtype=bool)
        present = [np.asarray(info[key]) for info in infos if info.get(key) is not None]
        if not present:
            continue
        fill = np.zeros_like(present[0])
        rows = [np.asarray(info[key]) if m else fill for info, m in zip(infos, mask, strict=True)]
        out[key] = np.stack(rows)
        out[f"_{key}"] = mask
    return out


class RealPongVectorEnv(gym.vector.VectorEnv[ArrayU8, npt.NDArray[np.int64], npt.NDArray[Any]]):
    """``num_envs`` real Pong sessions; keywords as :class:`gats_client.RealPongEnv`. Among
    several servers the sub-envs are spread (each placed on the least loaded), unless
    ``server`` names one for all; a step is one batch per server, all at once.

    ``newest_frame`` (default on): a step's reply carries each sub-env's newest frame
    alone, a quarter of the bytes, and the vector env stacks it onto the previous
    observation's last three (the observations are the same). Off, with ``stream``, and
    from a server whose ``info`` does not list the feature (an older one), every reply
    carries the whole stacks."""

    metadata: dict[str, Any] = {  # noqa: RUF012
        "render_modes": [],
        "autoreset_mode": AutoresetMode.NEXT_STEP,
    }
    kind = "real"

    def __init__(
        self,
        num_envs: int = 8,
        *,
        endpoint: str | None = None,
        namespace: str = protocol.DEFAULT_NAMESPACE,
        timeout: float = DEFAULT_TIMEOUT,
        zenoh_config: str | None = None,
        render_mode: str | None = None,
        stream: bool = False,
        server: str | None = None,
        newest_frame: bool = True,
        **options: Any,
    ) -> None:
        if num_envs < 1:
            raise ValueError("num_envs must be at least 1")
        if render_mode is not None:
            raise ValueError("the vector env does not render; use gats/RealPong-v0 for frames")
        self.num_envs = num_envs
        self.render_mode = None
        self.conn = Connection(endpoint, namespace, timeout, zenoh_config)
        opts = protocol.env_options(**options)
        self.env_ids: list[int] = []
        created: dict[str, Any] = {}
        try:
            for _ in range(num_envs):
                created = self.conn.create(self.kind, opts, server=server)
                self.env_ids.append(int(created["env_id"]))
        except GatsError:
            self.close()
            raise
        self.single_observation_space, self.single_action_space = spaces_of(created)
        self.observation_space = gym.vector.utils.batch_space(self.single_observation_space, num_envs)
        self.action_space = gym.vector.utils.batch_space(self.single_action_space, num_envs)
        self._needs_reset = np.zeros(num_envs, dtype=bool)
        self._newest_frame = newest_frame and not stream
        # The last observations, which newest-frame replies complete.
        self._last: ArrayU8 | None = None
        self._closed = False
        self._streams: list[Streamer] = []
        if stream:
            try:
                self._streams = [Streamer(self.conn, e) for e in self.env_ids]
            except GatsError:
                self.close()
                raise

    def _run(self, ops: list[dict[str, Any]]) -> list[dict[str, Any]]:
        if self._streams:
            # Every sub-env's op published, then every outcome taken: the server runs them
            # in parallel, as a batch.
            sops = [{k: v for k, v in op.items() if k != "env_id"} for op in ops]
            for streamer, sop in zip(self._streams, sops, strict=True):
                streamer.send(sop)
            return [s.receive(sop) for s, sop in zip(self._streams, sops, strict=True)]
        out = []
        for r in self.conn.batch(ops, newest_frame=self._newest_frame):
            if r.get("error") is not None:
                raise from_body(r["error"])
            out.append(r["ok"])
        return out

    def _collect(self, results: list[dict[str, Any]]) -> tuple[ArrayU8, dict[str, Any]]:
        # Each observation's bytes copied once, straight into the batch; a newest frame
        # (a step's reply with newest_frame) after the last observation's last three.
        shape = self.single_observation_space.shape
        assert shape is not None
        obs = np.empty((len(results), *shape), dtype=np.uint8)
        bodies = [r["obs"] for r in results]
        last = self._last
        newest = [i for i, b in enumerate(bodies) if b["shape"][0] != shape[0]] if last is not None else []
        if last is not None and newest:
            # The previous observations' last frames, every row in one copy.
            if len(newest) == len(bodies):
                obs[:, :-1] = last
            else:
                obs[newest, :-1] = last[newest]
        one, rows = (1, *shape[1:]), set(newest)
        for i, body in enumerate(bodies):
            if i in rows:
                obs[i, -1:] = protocol.array_view(body, one)
            else:
                obs[i] = protocol.array_view(body, shape)
        # What the next newest frames complete, kept apart from what the caller gets
        # (and may write to).
        self._last = obs[:, 1:].copy() if self._newest_frame else None
        return obs, stack_infos([r["info"] for r in results])

    def reset(
        self, *, seed: int | list[int | None] | None = None, options: dict[str, Any] | None = None
    ) -> tuple[ArrayU8, dict[str, Any]]:
        if options:
            raise ValueError(f"reset options are not supported: {options}")
        if seed is None:
            seeds: list[int | None] = [None] * self.num_envs
        elif isinstance(seed, int):
            seeds = [seed + i for i in range(self.num_envs)]
        else:
            if len(seed) != self.num_envs:
                raise ValueError(f"{len(seed)} seeds for {self.num_envs} envs")
            seeds = list(seed)
        results = self._run(
            [protocol.batch_op(e, reset=True, seed=s) for e, s in zip(self.env_ids, seeds, strict=True)]
        )
        self._needs_reset[:] = False
        return self._collect(results)

    def step(
        self, actions: Any
    ) -> tuple[
        ArrayU8, npt.NDArray[np.float64], npt.NDArray[np.bool_], npt.NDArray[np.bool_], dict[str, Any]
    ]:
        acts = np.asarray(actions)
        if acts.shape != (self.num_envs,) or not np.issubdtype(acts.dtype, np.integer):
            raise ValueError(f"actions must be {self.num_envs} integers, got shape {acts.shape} {acts.dtype}")
        ops = [
            protocol.batch_op(e, reset=True)
            if self._needs_reset[i]
            else protocol.batch_op(e, action=int(acts[i]))
            for i, e in enumerate(self.env_ids)
        ]
        results = self._run(ops)
        obs, infos = self._collect(results)
        rewards = np.array([r["reward"] for r in results], dtype=np.float64)
        terminated = np.array([r["terminated"] for r in results], dtype=bool)
        truncated = np.array([r["truncated"] for r in results], dtype=bool)
        self._needs_reset = terminated | truncated
        return obs, rewards, terminated, truncated, infos

    def close_extras(self, **kwargs: Any) -> None:
        for streamer in getattr(self, "_streams", []):
            streamer.close()
        self._streams = []
        for e in self.env_ids:
            with contextlib.suppress(GatsError):  # closing never raises; sessions may have expired
                self.conn.env_request(e, "close", {})
        self.env_ids = []


class DreamPongVectorEnv(RealPongVectorEnv):
    """``num_envs`` dream sessions stepped by one batched request; the server runs their
    model steps as one batched GDM + RP call."""

    kind = "dream"
