"""The camera axis of the job's compiled step, sharded over this process's local devices.

XLA:CPU runs the detector of one program on about one core (docs/speed.md). A process started with several host
devices (``JAX_NUM_CPU_DEVICES=2``, or ``jax.config.update("jax_num_cpu_devices", 2)`` before JAX is first used)
can run each device's share of the cameras on its own thread: :class:`CameraSharding` puts the step's frames, sizes,
camera mask and tracker state on a one-axis mesh over the cameras (``jax.sharding``), with the detector's params
replicated, and ``detect_track_step`` is partitioned by XLA along that axis. Every camera's computation is its own
(the detector and the tracker are batched over cameras), so the rows are the same as on one device
(``tests/job/test_job_sharding.py`` checks byte-identical CSVs).

A camera count that the devices do not divide is padded with invalid cameras (no frame, no detections, an empty
tracker) up to ``shards * per_device``, where ``per_device = ceil(cameras / devices)`` and ``shards`` the fewest
devices that carry that many each; the outputs and the state handed back are the real cameras only.
"""

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

AXIS = "cameras"


def camera_layout(num_cameras: int, num_devices: int) -> tuple[int, int]:
    """(shards, padded camera count) for ``num_cameras`` over at most ``num_devices`` devices: each shard holds
    ``ceil(num_cameras / num_devices)`` cameras and no shard is only padding. (1, num_cameras) means unsharded."""
    if num_cameras < 1 or num_devices < 1:
        raise ValueError(
            f"need at least one camera and one device, got {num_cameras} and {num_devices}"
        )
    per_device = -(-num_cameras // num_devices)
    shards = -(-num_cameras // per_device)
    return shards, shards * per_device


@partial(jax.jit, static_argnames=("num",))
def _take(tree, num: int):
    """The first ``num`` cameras of every leaf (one dispatch for the whole tree)."""
    return jax.tree.map(lambda x: x[:num], tree)


@jax.jit
def _concat(tree, extra):
    return jax.tree.map(lambda x, e: jnp.concatenate([x, e.astype(x.dtype)]), tree, extra)


class CameraSharding:
    """Places one step of ``num_cameras`` cameras on a mesh over the local devices (see the module docstring).

    ``CameraSharding.for_cameras(n)`` is None when there is one local device or one camera: the job then runs
    exactly as before. (Several GPUs would be sharded alike; only host CPU devices were tested.)
    """

    def __init__(self, num_cameras: int, devices):
        self.num_cameras = int(num_cameras)
        self.shards, self.padded = camera_layout(self.num_cameras, len(devices))
        self.devices = list(devices)[: self.shards]
        from jax.sharding import Mesh, NamedSharding, PartitionSpec

        self.mesh = Mesh(np.array(self.devices), (AXIS,))
        self.split = NamedSharding(self.mesh, PartitionSpec(AXIS))
        self.whole = NamedSharding(self.mesh, PartitionSpec())
        self._params: dict[int, object] = {}  # id(params) -> (params, replicated copy)
        self._state_out = None  # the (real-camera) state last handed back, and its padded twin
        self._state_padded = None

    @classmethod
    def for_cameras(cls, num_cameras: int, devices=None) -> "CameraSharding | None":
        devices = jax.local_devices() if devices is None else list(devices)
        if len(devices) < 2 or num_cameras < 2:
            return None
        return cls(num_cameras, devices)

    @property
    def pad(self) -> int:
        return self.padded - self.num_cameras

    def params(self, params):
        """``params`` replicated on the mesh (once per params object)."""
        hit = self._params.get(id(params))
        if hit is None or hit[0] is not params:
            hit = (params, jax.device_put(params, self.whole))
            self._params = {id(params): hit}
        return hit[1]

    def put_frames(self, frames):
        """Frames (C, H, W, 3) padded and split over the mesh: each device holds its own cameras' frames."""
        frames = np.asarray(frames)
        if self.pad:
            frames = np.concatenate([frames, np.zeros((self.pad, *frames.shape[1:]), frames.dtype)])
        return jax.device_put(frames, self.split)

    def placed(self, frames) -> bool:
        """Whether ``frames`` already are what :meth:`put_frames` gives (padded and split over this mesh)."""
        return (
            isinstance(frames, jax.Array)
            and frames.shape[0] == self.padded
            and frames.sharding == self.split
        )

    def frames(self, frames, sizes, camera_valid):
        """Frames (C, H, W, 3) (or frames already placed by :meth:`put_frames`), sizes (C, 2), mask (C,) padded
        and split over the mesh."""
        if not self.placed(frames):
            frames = self.put_frames(frames)
        sizes = np.asarray(sizes, np.int32)
        if self.pad:
            sizes = np.concatenate([sizes, np.ones((self.pad, 2), np.int32)])
        return frames, jax.device_put(sizes, self.split), self.camera_mask(camera_valid)

    def camera_mask(self, camera_valid):
        """The camera mask (C,) padded with invalid cameras and split over the mesh."""
        camera_valid = np.asarray(camera_valid, bool)
        if self.pad:
            camera_valid = np.concatenate([camera_valid, np.zeros((self.pad,), bool)])
        return jax.device_put(camera_valid, self.split)

    def state_in(self, state, empty_state):
        """The tracker state of the padded cameras on the mesh. ``empty_state(n)`` makes n fresh camera states
        (for the padding). The state this object handed back last step is recognised and its padded twin reused."""
        if self.pad == 0:
            return jax.device_put(state, self.split)
        if state is self._state_out and self._state_padded is not None:
            return self._state_padded
        return jax.device_put(_concat(state, empty_state(self.pad)), self.split)

    def state_out(self, state_padded):
        """The real cameras' state (handed to the caller); remembers the padded one for the next step."""
        if self.pad == 0:
            return state_padded
        out = _take(state_padded, self.num_cameras)
        self._state_out, self._state_padded = out, state_padded
        return out

    def outputs(self, tree):
        """Step outputs of the real cameras only."""
        return tree if self.pad == 0 else _take(tree, self.num_cameras)
