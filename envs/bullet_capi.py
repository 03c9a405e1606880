"""Two of pybullet's hot calls through Bullet's C API: the batch ray cast without its Python result tuples, and
the physics step without the GIL.

``pybullet`` is a thin Python layer over Bullet's C client API. Its ``rayTestBatch`` creates a batch ray-cast
command (``b3CreateRaycastBatchCommandInit``), adds the rays, submits it, and then builds one Python tuple per ray
(object id, link, fraction, hit position, hit normal: ten Python objects per ray); that last part is serial, holds the
GIL, and was about half of each LIDAR ray's cost on the 2-core machines (rays of near-zero length still cost
0.5-0.8 µs through ``rayTestBatch``, measured; shared/notes/performance.md). ``stepSimulation`` holds the GIL for the
whole physics step, so a second world in a second Python thread cannot run beside it. :class:`BulletCClient` sends
the *same* commands to the *same* physics client through the functions the pybullet extension module exports
(``b3RaycastBatchAddRays``, ``b3InitStepSimulationCommand``, ``b3SubmitClientCommandAndWaitStatus``,
``b3GetRaycastInformation``, ...), reads the hit fractions straight out of Bullet's result array into numpy, and,
being ``ctypes`` calls, releases the GIL while Bullet works. Geometry, threads, physics and results are Bullet's own:
the fractions are bit-identical to ``rayTestBatch``'s (checked on every client's first cast and in the tests) and the
steps identical to ``stepSimulation``'s.

The one thing pybullet does not export is the map from a Python client id to its C handle (a static array,
``sPhysicsClients1`` in ``pybullet.c``). Its address is read from the extension module's ELF symbol table (pybullet's
wheels ship it unstripped) and relocated by the load address of an exported function. Wherever that fails (a
stripped or different build, not Linux), :func:`bullet_c_client` returns ``None`` with the reason, and the caller
keeps pybullet's own calls.
"""

from __future__ import annotations

import ctypes
import functools
import struct
import sys

import numpy as np
import pybullet as p

__all__ = ["BulletCClient", "bullet_c_client", "capi_unavailable_reason"]

#: ``sizeof(struct b3RayHitInfo)`` (SharedMemoryPublic.h): double fraction; int body, link; double pos[3], normal[3].
_HIT_INFO_DOUBLES = 8


class _RaycastInformation(ctypes.Structure):
    # struct b3RaycastInformation { int m_numRayHits; struct b3RayHitInfo* m_rayHits; }
    _fields_ = [("num_ray_hits", ctypes.c_int), ("ray_hits", ctypes.c_void_p)]


def _elf_symbols(path: str, names: tuple[str, ...]) -> dict[str, int]:
    """``st_value`` of each of ``names`` in the ELF64 ``.symtab`` of ``path`` (missing names are left out)."""
    with open(path, "rb") as f:
        header = f.read(64)
        if header[:4] != b"\x7fELF" or header[4] != 2 or header[5] != 1:
            raise OSError("not a little-endian ELF64 file")
        (shoff,) = struct.unpack_from("<Q", header, 0x28)
        shentsize, shnum = struct.unpack_from("<HH", header, 0x3A)
        f.seek(shoff)
        sections = [struct.unpack_from("<IIQQQQIIQQ", f.read(shentsize)) for _ in range(shnum)]
        symtab = next((s for s in sections if s[1] == 2), None)  # SHT_SYMTAB
        if symtab is None:
            raise OSError("no .symtab (stripped)")
        strtab = sections[symtab[6]]  # sh_link: the symbol names' string table
        f.seek(symtab[4])
        symbols = np.frombuffer(
            f.read(symtab[5]),
            dtype=np.dtype([("name", "<u4"), ("info", "u1"), ("other", "u1"), ("shndx", "<u2"), ("value", "<u8"),
                            ("size", "<u8")]),
        )
        f.seek(strtab[4])
        strings = f.read(strtab[5])
    found = {}
    for name in names:
        offset = strings.find(b"\0" + name.encode() + b"\0")
        if offset < 0:
            continue
        match = np.flatnonzero(symbols["name"] == offset + 1)
        if match.size:
            found[name] = int(symbols["value"][match[0]])
    return found


@functools.lru_cache(maxsize=1)
def _capi() -> tuple[ctypes.CDLL, int] | str:
    """The pybullet library with typed C functions and the address of its client-handle table, or why not."""
    if not sys.platform.startswith("linux"):
        return f"needs Linux (ELF symbols), running on {sys.platform}"
    path = p.__file__
    try:
        lib = ctypes.CDLL(path)  # the already-loaded extension module: dlopen returns the same mapping
        symbols = _elf_symbols(path, ("sPhysicsClients1", "b3GetStatusType"))
    except OSError as err:
        return f"cannot read {path}: {err}"
    if set(symbols) != {"sPhysicsClients1", "b3GetStatusType"}:
        return f"{path} does not list pybullet's client table (sPhysicsClients1) in its symbol table"
    load_bias = ctypes.cast(lib.b3GetStatusType, ctypes.c_void_p).value - symbols["b3GetStatusType"]
    # pointers pass as plain addresses (c_void_p): ndarray.ctypes.data costs far less than building typed pointers
    void_p, c_int = ctypes.c_void_p, ctypes.c_int
    signatures = {
        "b3CreateRaycastBatchCommandInit": ([void_p], void_p),
        "b3RaycastBatchSetNumThreads": ([void_p, c_int], None),
        "b3RaycastBatchSetCollisionFilterMask": ([void_p, c_int], None),
        "b3RaycastBatchAddRays": ([void_p, void_p, void_p, void_p, c_int], None),
        "b3SubmitClientCommandAndWaitStatus": ([void_p, void_p], void_p),
        "b3GetStatusType": ([void_p], c_int),
        "b3GetRaycastInformation": ([void_p, ctypes.POINTER(_RaycastInformation)], None),
        "b3CanSubmitCommand": ([void_p], c_int),
        "b3InitStepSimulationCommand": ([void_p], void_p),
    }
    for name, (args, result) in signatures.items():
        fn = getattr(lib, name)
        fn.argtypes, fn.restype = args, result
    return lib, load_bias + symbols["sPhysicsClients1"]


def capi_unavailable_reason() -> str | None:
    """``None`` when :class:`BulletCClient` can run here, else why it cannot."""
    found = _capi()
    return found if isinstance(found, str) else None


class BulletCClient:
    """Ray batches and physics steps of pybullet client ``client_id`` through Bullet's C API (GIL released).

    :meth:`cast` is equivalent to ``np.array([h[2] for h in p.rayTestBatch(ray_from, ray_to, numThreads=threads,
    collisionFilterMask=mask, physicsClientId=client_id)])``, without the per-ray Python objects. The first call is
    cast both ways and must agree exactly, which also pins the status code of a completed cast; every later call
    checks that status and the number of results, so a failed command raises instead of returning stale data.

    Args:
        client_id: what ``p.connect`` returned; the client must stay connected while this caster is used.
        collision_filter_mask: as ``rayTestBatch``'s ``collisionFilterMask`` (-1: every group).
    """

    def __init__(self, client_id: int, collision_filter_mask: int = -1):
        found = _capi()
        if isinstance(found, str):
            raise RuntimeError(f"Bullet's C API is not reachable: {found}")
        self._lib, table = found
        if not 0 <= client_id < 1024:  # MAX_PHYSICS_CLIENTS in pybullet.c
            raise ValueError(f"client_id: must be a pybullet client id in [0, 1024), got {client_id!r}")
        if not p.isConnected(physicsClientId=client_id):
            raise ValueError(f"client_id: pybullet client {client_id} is not connected")
        self._client_id = client_id
        # pybullet zeroes this slot on disconnect and may reuse it for a later client: every call compares it with
        # the handle read here, so a stale handle is never used (it would crash the process)
        self._slot = ctypes.c_void_p.from_address(table + ctypes.sizeof(ctypes.c_void_p) * client_id)
        self._handle = self._slot.value
        if not self._handle or not self._lib.b3CanSubmitCommand(self._handle):
            raise RuntimeError(f"no C handle found for pybullet client {client_id}")
        self._mask = int(collision_filter_mask)
        self._completed_status: int | None = None  # learnt from the first (cross-checked) cast
        self._info = _RaycastInformation()
        self._info_ref = ctypes.byref(self._info)

    def cast(self, ray_from: np.ndarray, ray_to: np.ndarray, threads: int, out: np.ndarray | None = None) -> np.ndarray:
        """Hit fractions ``[R]`` (1.0: no hit) of rays ``ray_from[i] -> ray_to[i]`` (``[R, 3]`` float64, R <= 16,383:
        the same limit as ``rayTestBatch``); written into ``out`` when given."""
        ray_from = np.ascontiguousarray(ray_from, dtype=np.float64)
        ray_to = np.ascontiguousarray(ray_to, dtype=np.float64)
        count = ray_from.shape[0]
        if ray_from.shape != (count, 3) or ray_to.shape != (count, 3) or not 0 < count < p.MAX_RAY_INTERSECTION_BATCH_SIZE:
            raise ValueError(
                f"ray_from/ray_to: expected two [R, 3] arrays with 0 < R < {p.MAX_RAY_INTERSECTION_BATCH_SIZE}, "
                f"got {ray_from.shape} and {ray_to.shape}"
            )
        lib, handle = self._lib, self._live_handle()
        command = lib.b3CreateRaycastBatchCommandInit(handle)
        lib.b3RaycastBatchSetNumThreads(command, int(threads))
        lib.b3RaycastBatchAddRays(handle, command, ray_from.ctypes.data, ray_to.ctypes.data, count)
        if self._mask != -1:
            lib.b3RaycastBatchSetCollisionFilterMask(command, self._mask)
        status = lib.b3GetStatusType(lib.b3SubmitClientCommandAndWaitStatus(handle, command))
        info = self._info
        lib.b3GetRaycastInformation(handle, self._info_ref)
        if info.num_ray_hits != count or (self._completed_status is not None and status != self._completed_status):
            raise RuntimeError(
                f"Bullet's batch ray cast failed: status {status}, {info.num_ray_hits} results for {count} rays"
            )
        # Bullet's result array, viewed in place: every _HIT_INFO_DOUBLES-th double is a hit fraction
        hits = np.frombuffer((ctypes.c_char * (count * _HIT_INFO_DOUBLES * 8)).from_address(info.ray_hits),
                             dtype=np.float64)
        if out is None:
            out = np.empty(count, dtype=np.float64)
        out[:] = hits[0::_HIT_INFO_DOUBLES]
        if self._completed_status is None:
            self._check_against_pybullet(ray_from, ray_to, threads, out)
            self._completed_status = status
        return out

    def step_simulation(self, count: int = 1) -> None:
        """``count`` times ``p.stepSimulation(physicsClientId=client_id)``, the same command, without the GIL."""
        lib, handle = self._lib, self._live_handle()
        for _ in range(int(count)):
            lib.b3SubmitClientCommandAndWaitStatus(handle, lib.b3InitStepSimulationCommand(handle))

    def _live_handle(self) -> int:
        if self._slot.value != self._handle:
            raise RuntimeError(f"pybullet client {self._client_id} was disconnected")
        return self._handle

    def _check_against_pybullet(self, ray_from, ray_to, threads, fractions) -> None:
        reference = p.rayTestBatch(ray_from, ray_to, numThreads=int(threads), collisionFilterMask=self._mask,
                                   physicsClientId=self._client_id)
        expected = np.fromiter((h[2] for h in reference), dtype=np.float64, count=len(reference))
        if expected.shape != fractions.shape or not np.array_equal(expected, fractions):
            raise RuntimeError(
                "Bullet's C API returned other hit fractions than rayTestBatch for the same rays (an unexpected "
                "pybullet build): use rayTestBatch (env.ray_api='python')"
            )


def bullet_c_client(client_id: int, collision_filter_mask: int = -1) -> tuple[BulletCClient | None, str | None]:
    """A :class:`BulletCClient` for ``client_id``, or ``(None, reason)`` where the C API cannot be reached."""
    reason = capi_unavailable_reason()
    if reason is not None:
        return None, reason
    try:
        return BulletCClient(client_id, collision_filter_mask), None
    except RuntimeError as err:
        return None, str(err)
