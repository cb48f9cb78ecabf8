"""The XCSF reaching policy: input features, default action, parameter vector, policy files, training.

Notation: a state (arm_sim.PlantState, batch B) and a target (B, 2) give the input
    x = ((x*, y*) - c) / h, ((x, y) - c) / h, qd / v_bound          (B, 6)   inputs "absolute"
    x = g ((x*, y*) - (x, y)) / h, ((x, y) - c) / h, qd / v_bound   (B, 6)   inputs "relative"
with c, h the centre and half-size of the reachable workspace's bounding box (targets and hand),
v_bound the joint-velocity bound (rad/s) and g the error gain.  "absolute" is the paper's input; in
"relative" (ours, issue 7) a classifier's region is placed in hand-to-target error coordinates, so
one classifier near zero error serves the final approach to every target it is near, and the
policy generalises over the workspace (measured in the README).  The output is the XCSF prediction clipped to [0, 1]^6; where
no classifier matches, the default action is zero (no excitation).

Policy files (.npz, read with allow_pickle=False): `format` = "adaptive_reach.xcsf_policy",
`format_version`, `meta` (JSON: plant parameters, policy settings, version, provenance) and the XCSF
population as `xcsf.<key>` arrays.  Writes are atomic (temporary file + rename).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import tempfile
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping, Optional, Sequence

import numpy as np

from arm_sim import ArmParams, PlantState, hand_position
from arm_sim.plant import hand_xy

from . import DEFAULT_POLICY  # noqa: F401 - re-exported
from . import _kernels as _k
from .xcsf import XCSF, XCSFParams

POLICY_FORMAT = "adaptive_reach.xcsf_policy"
POLICY_FORMAT_VERSION = 1
INPUT_MODES = ("absolute", "relative")


class PolicyFileError(ValueError):
    """A policy file that cannot be used: missing, corrupt, foreign or from a newer version."""


#: A policy file's arrays are read only up to this many bytes each (the largest shipped policy's
#: population is ~3 MB): a damaged size field cannot make the reader allocate more.
MAX_POLICY_ARRAY_BYTES = 1 << 28


def read_policy_arrays(path: str | os.PathLike) -> dict:
    """The arrays of an .npz policy file, every one checked before it is read: a zip archive, members
    that are .npy arrays of plain (non-object) dtypes whose declared size fits in what the member
    holds.  PolicyFileError with the reason otherwise (never a pickle, never an unbounded read)."""
    path = Path(path)
    try:
        with open(path, "rb") as fh:
            if fh.read(4) != b"PK\x03\x04":
                raise PolicyFileError(f"{path}: not a readable policy file (not an .npz archive)")
        out = {}
        with zipfile.ZipFile(path) as zf:
            for info in zf.infolist():
                name = info.filename[:-4] if info.filename.endswith(".npy") else info.filename
                if info.file_size > MAX_POLICY_ARRAY_BYTES:
                    raise PolicyFileError(f"{path}: member {name!r} declares {info.file_size} bytes")
                with zf.open(info) as member:
                    major, minor = np.lib.format.read_magic(member)
                    if (major, minor) == (1, 0):
                        shape, _, dtype = np.lib.format.read_array_header_1_0(member)
                    elif (major, minor) == (2, 0):
                        shape, _, dtype = np.lib.format.read_array_header_2_0(member)
                    else:
                        raise PolicyFileError(f"{path}: member {name!r}: .npy version {major}.{minor}")
                    header = member.tell()
                if dtype.hasobject:
                    raise PolicyFileError(f"{path}: member {name!r} holds Python objects (refused: a "
                                          f"policy file holds numbers and text only)")
                n = int(np.prod(shape, dtype=np.float64)) * dtype.itemsize
                if n != info.file_size - header:
                    raise PolicyFileError(f"{path}: member {name!r} declares {n} bytes of data, holds "
                                          f"{info.file_size - header}")
                with zf.open(info) as member:
                    out[name] = np.lib.format.read_array(member, allow_pickle=False)
        return out
    except PolicyFileError:
        raise
    except Exception as exc:  # noqa: BLE001 - zipfile, zlib, numpy's header parser: a damaged file
        raise PolicyFileError(f"{path}: not a readable policy file ({type(exc).__name__}: "
                              f"{str(exc)[:200]})") from None


def _field(default, description, unit="", low=None, high=None, choices=None):
    return field(default=default, metadata={"description": description, "unit": unit, "low": low,
                                            "high": high, "choices": choices})


@dataclass(frozen=True)
class PolicySettings:
    """How states become XCSF inputs."""

    velocity_bound: float = _field(100.0, "joint-velocity normalisation bound (the paper: 100)", "rad/s",
                                   1e-3, 1e4)
    workspace_margin: float = _field(0.0, "extra margin around the workspace box before normalising", "m",
                                     0.0, 1.0)
    inputs: str = _field("absolute", "first two inputs: the target (absolute, the paper's) or the "
                         "hand-to-target error times error_gain (relative)", choices=INPUT_MODES)
    error_gain: float = _field(6.0, "gain on the normalised hand-to-target error (inputs relative)", "",
                               1e-3, 1e3)

    def __post_init__(self):
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            choices = f.metadata["choices"]
            if choices is not None:
                if v not in choices:
                    raise ValueError(f"PolicySettings.{f.name}={v!r}: expected one of {choices}")
                continue
            lo, hi = f.metadata["low"], f.metadata["high"]
            if (not isinstance(v, (int, float, np.floating, np.integer)) or isinstance(v, bool)
                    or not np.isfinite(v) or (lo is not None and v < lo) or (hi is not None and v > hi)):
                raise ValueError(f"PolicySettings.{f.name}={v!r} outside [{lo}, {hi}]")

    @property
    def relative(self) -> bool:
        return self.inputs == "relative"

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: Mapping) -> "PolicySettings":
        unknown = sorted(set(d) - {f.name for f in dataclasses.fields(cls)})
        if unknown:
            raise ValueError(f"unknown PolicySettings keys: {unknown}")
        return cls(**d)


def workspace_box(p: ArmParams, n: int = 181) -> tuple[np.ndarray, np.ndarray]:
    """(centre (2,), half-size (2,)) of the bounding box of the hand positions over the joint ranges."""
    q1 = np.linspace(p.q_min[0], p.q_max[0], n)
    q2 = np.linspace(p.q_min[1], p.q_max[1], n)
    xy = hand_position(p, np.stack(np.meshgrid(q1, q2), axis=-1).reshape(-1, 2))
    lo, hi = xy.min(axis=0), xy.max(axis=0)
    return (lo + hi) / 2, (hi - lo) / 2


class Features:
    """The state -> XCSF input map (see the module docstring)."""

    def __init__(self, params: ArmParams, settings: PolicySettings):
        self.params = params
        self.settings = settings
        centre, half = workspace_box(params)
        self.centre = centre
        self.half = half + settings.workspace_margin
        self._scalars = (*(float(v) for v in self.centre), *(float(v) for v in self.half),
                         float(settings.error_gain), float(settings.velocity_bound))

    def __call__(self, q: np.ndarray, qd: np.ndarray, target: np.ndarray) -> np.ndarray:
        """Inputs (B, 6) from joint angles q (B, 2), velocities qd (B, 2) and targets (B, 2).

        Computed column by column: numpy runs an operation on a (B, 2) array broadcast against a
        (2,) one (or written into x[:, 0:2]) two elements at a time, several times slower."""
        x = np.empty((q.shape[0], 6))
        target, qd = np.asarray(target, dtype=float), np.asarray(qd, dtype=float)
        c, h = self.centre, self.half
        for j, v in enumerate((target[..., 0], target[..., 1]) + hand_xy(self.params, q)):
            np.subtract(v, c[j % 2], out=x[:, j])
            x[:, j] /= h[j % 2]
        if self.settings.relative:
            for j in (0, 1):
                x[:, j] -= x[:, j + 2]
                x[:, j] *= self.settings.error_gain
        np.divide(qd[..., 0], self.settings.velocity_bound, out=x[:, 4])
        np.divide(qd[..., 1], self.settings.velocity_bound, out=x[:, 5])
        return x

    def single(self, q1: float, q2: float, w1: float, w2: float, tx: float, ty: float) -> list[float]:
        """The inputs of one state as 6 floats: __call__'s expressions in its order, in scalar
        arithmetic (math's cosine and sine; the tests check the two agree)."""
        p = self.params
        cx, cy, hx, hy, gain, vb = self._scalars
        q12 = q1 + q2
        x = [(tx - cx) / hx, (ty - cy) / hy,
             (p.l1 * math.cos(q1) + p.l2 * math.cos(q12) - cx) / hx,
             (p.l1 * math.sin(q1) + p.l2 * math.sin(q12) - cy) / hy, w1 / vb, w2 / vb]
        if self.settings.relative:
            x[0] = (x[0] - x[2]) * gain
            x[1] = (x[1] - x[3]) * gain
        return x


class XCSFPolicy:
    """A reactive policy (state, target) -> u in [0, 1]^6 backed by an XCSF population.

    Usable directly as an arm_sim rollout policy: policy(state, target, rows, k) -> (B, 6).
    """

    def __init__(self, model: XCSF, params: ArmParams, settings: Optional[PolicySettings] = None,
                 version: int = 0, provenance: Optional[dict] = None):
        if model.n_in != 6 or model.n_out != 6:
            raise ValueError(f"the policy needs an XCSF with 6 inputs and 6 outputs, got "
                             f"{model.n_in} -> {model.n_out}")
        self.model = model
        self.params = params
        self.settings = settings or PolicySettings()
        self.features = Features(params, self.settings)
        cx, cy, hx, hy, gain, vb = self.features._scalars
        self._command_scalars = np.array([params.l1, params.l2, cx, cy, hx, hy, gain, vb])
        self.version = int(version)
        self.provenance = dict(provenance or {})

    # ---- acting ----
    def inputs(self, state: PlantState, target: np.ndarray) -> np.ndarray:
        return self.features(state.q, state.qd, np.broadcast_to(target, (state.batch, 2)))

    def act(self, state: PlantState, target: np.ndarray) -> np.ndarray:
        """Commands (B, 6) in [0, 1]; zeros (the default action) where no classifier matches."""
        return np.clip(self.model.predict(self.inputs(state, target)), 0.0, 1.0)

    def __call__(self, state: PlantState, target: np.ndarray, rows: np.ndarray, k: int) -> np.ndarray:
        return self.act(state, target)

    def command(self, q, qd, target) -> np.ndarray:
        """One command (6,) from q (2,), qd (2,), target (2,) (the node's per-step call)."""
        s = np.concatenate([np.asarray(v, dtype=float).reshape(2) for v in (q, qd, target)])
        args = self.model._gemv_args()
        if args is not None:       # features, prediction and clipping in one compiled call
            u = np.empty(6)
            if not _k.policy_command_kernel(s, self._command_scalars, self.settings.relative,
                                            *args, u, self.model._dims):
                raise ValueError("X must be finite")   # XCSF.predict's own check
            return u
        q1, q2, w1, w2, tx, ty = s.tolist()
        x = self.features.single(q1, q2, w1, w2, tx, ty)
        if not all(map(math.isfinite, x)):
            raise ValueError("X must be finite")       # XCSF.predict's own check
        u = self.model.predict_one(np.array(x))
        return np.minimum(np.maximum(u, 0.0, out=u), 1.0, out=u)     # np.clip's result, cheaper

    def with_samples(self, thetas: np.ndarray, sample_of_episode: np.ndarray) -> Callable:
        """A rollout policy where episode b uses theta = thetas[sample_of_episode[b]] (CEPS batches).

        thetas are copied when the policy is made."""
        model = self.model
        thetas = np.array(thetas, dtype=np.float64)
        sample_of_episode = np.asarray(sample_of_episode, dtype=np.int64)
        # An episode's target inputs x[:, :2] never change (absolute inputs): each distinct target is
        # a group whose classifiers are matched on the target's slice (XCSF.fixed_input_index), the
        # same matches found faster. Episodes get their group on first sight (and again if their
        # target changes, e.g. when the policy is reused for another rollout). Relative inputs
        # change at every step: those are matched row by row.
        grouped = not self.settings.relative
        group_of_episode = np.full(sample_of_episode.shape[0], -1, dtype=np.int64)
        cache = {"values": np.empty((0, 2)), "index": None}

        def groups(x, rows):
            values = cache["values"]
            g = group_of_episode[rows]
            stale = g < 0
            if values.shape[0]:   # and where the target moved (column by column, see Features)
                gv = np.take(values, g, axis=0)
                stale |= x[:, 0] != gv[:, 0]
                stale |= x[:, 1] != gv[:, 1]
            if cache["index"] is not None and not model.fixed_index_is_current(cache["index"]):
                cache["index"] = model.fixed_input_index(values)   # the conditions changed
            if stale.any():
                new, inv = np.unique(x[stale, :2], axis=0, return_inverse=True)
                known = {tuple(v): j for j, v in enumerate(values.tolist())}
                fresh = [v for v in new.tolist() if tuple(v) not in known]
                if fresh or cache["index"] is None:
                    values = np.vstack([values, np.array(fresh, dtype=float).reshape(-1, 2)])
                    known.update({tuple(v): j for j, v in enumerate(values.tolist())})
                    cache["values"] = values
                    cache["index"] = model.fixed_input_index(values)
                ids = np.array([known[tuple(v)] for v in new.tolist()], dtype=np.int64)
                group_of_episode[rows[stale]] = ids[inv.reshape(-1)]
                g = group_of_episode[rows]
            return g

        def policy(state, target, rows, k):
            x = self.inputs(state, target)
            rows = np.asarray(rows, dtype=np.int64)
            fixed = None
            if grouped and model.n_active:
                g = groups(x, rows)
                fixed = (cache["index"], g)
            return np.clip(model.predict_with_params(x, thetas, sample_of_episode[rows], fixed=fixed),
                           0.0, 1.0)

        return policy

    def episode_inputs(self, theta: np.ndarray, targets: np.ndarray, params: Optional[ArmParams] = None) -> list:
        """The inputs X (K_b + 1, 6) at every state of theta's closed-loop episode to each target b:
        what LCEPS matches classifiers on (episode_data without the costs)."""
        return self.episode_data(theta, targets, params)[0]

    def episode_data(self, theta: np.ndarray, targets: np.ndarray,
                     params: Optional[ArmParams] = None) -> tuple[list, np.ndarray]:
        """(inputs, J): the inputs X (K_b + 1, 6) at every state of theta's closed-loop episode to each
        target b and each episode's cost J (M,), from one recorded, batched rollout on the plant model
        (params or the policy's)."""
        from arm_sim import rollout
        targets = np.asarray(targets, dtype=float).reshape(-1, 2)
        res = rollout(params or self.params, self.with_samples(np.asarray(theta, dtype=float)[None, :],
                                                     np.zeros(len(targets), dtype=np.int64)),
                      targets, record=True)
        tr = res.trajectories
        out = []
        for b in range(len(targets)):
            k = int(res.steps[b])
            out.append(self.features(tr.q[b, :k + 1], tr.qd[b, :k + 1], np.broadcast_to(targets[b], (k + 1, 2))))
        return out, np.asarray(res.J, dtype=float)

    # ---- parameters (CEPS) ----
    def get_param_vector(self) -> np.ndarray:
        return self.model.get_param_vector()

    def set_param_vector(self, theta) -> None:
        self.model.set_param_vector(theta)

    def param_slices(self) -> list:
        return self.model.param_slices()

    @property
    def n_params(self) -> int:
        return int(self.model.n_params)

    @property
    def n_classifiers(self) -> int:
        return int(self.model.n_active)

    def matched_classifiers(self, q: np.ndarray, qd: np.ndarray, target: np.ndarray) -> np.ndarray:
        """Indices of the classifiers matching any of the states q, qd (T, 2) for target(s) (T, 2) or (2,)."""
        ok = np.all(np.isfinite(q), axis=1) & np.all(np.isfinite(qd), axis=1)
        x = self.features(q[ok], qd[ok], np.broadcast_to(target, q.shape)[ok])
        return self.model.matched_classifiers(x)

    def param_weights(self, classifiers: Sequence[int]) -> np.ndarray:
        """w (n_params,) = 1 on the parameters of the given classifiers, else 0 (LCEPS)."""
        w = np.zeros(self.n_params)
        size = self.model.n_out * (self.model.n_in + 1)
        for i in classifiers:
            w[int(i) * size:(int(i) + 1) * size] = 1.0
        return w

    # ---- files ----
    def to_arrays(self) -> dict:
        meta = {"params": self.params.to_dict(), "settings": self.settings.to_dict(),
                "version": self.version, "provenance": self.provenance}
        out = {"format": np.array(POLICY_FORMAT), "format_version": np.array(POLICY_FORMAT_VERSION),
               "meta": np.array(json.dumps(meta, sort_keys=True))}
        for k, v in self.model.to_dict().items():
            out["xcsf." + k] = np.asarray(v)
        return out

    def save(self, path: str | os.PathLike) -> Path:
        """Write the policy atomically (temporary file in the same folder, then rename)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
        try:
            with os.fdopen(fd, "wb") as fh:
                np.savez_compressed(fh, **self.to_arrays())
                fh.flush()
                os.fsync(fh.fileno())
            umask = os.umask(0)
            os.umask(umask)
            os.chmod(tmp, 0o666 & ~umask)      # mkstemp makes 0600; a policy file is an ordinary file
            os.replace(tmp, path)
        except BaseException:
            if os.path.exists(tmp):
                os.unlink(tmp)
            raise
        return path

    @classmethod
    def load(cls, path: str | os.PathLike, rng: Optional[np.random.Generator] = None) -> "XCSFPolicy":
        """Read a policy file; PolicyFileError with the reason if it is missing, corrupt or foreign."""
        path = Path(path)
        if not path.is_file():
            raise PolicyFileError(f"{path}: no such policy file")
        return cls.from_arrays(read_policy_arrays(path), str(path), rng)

    @classmethod
    def from_arrays(cls, arrays: Mapping[str, Any], where: str = "policy",
                    rng: Optional[np.random.Generator] = None) -> "XCSFPolicy":
        fmt = str(arrays.get("format", ""))
        if fmt != POLICY_FORMAT:
            raise PolicyFileError(f"{where}: not an adaptive_reach policy (format {fmt[:80]!r})")
        try:
            version = int(arrays["format_version"])
            meta = json.loads(str(arrays["meta"]))
            if not isinstance(meta, dict):
                raise TypeError("meta is not a JSON object")
        except (KeyError, ValueError, TypeError, OverflowError) as exc:
            raise PolicyFileError(f"{where}: damaged header ({exc})") from None
        if version > POLICY_FORMAT_VERSION:
            raise PolicyFileError(f"{where}: policy format version {version} is newer than this software "
                                  f"reads ({POLICY_FORMAT_VERSION}); update adaptive_reach")
        try:
            params = ArmParams.from_dict(meta["params"])
            settings = PolicySettings.from_dict(meta["settings"])
            model = XCSF.from_dict({k[5:]: v for k, v in arrays.items() if k.startswith("xcsf.")}, rng)
            policy = cls(model, params, settings, version=int(meta.get("version", 0)),
                         provenance=meta.get("provenance", {}))
            theta = policy.get_param_vector()
        except Exception as exc:  # noqa: BLE001 - whatever a damaged population raises is a refusal
            raise PolicyFileError(f"{where}: invalid policy contents ({type(exc).__name__}: "
                                  f"{str(exc)[:200]})") from None
        if not np.all(np.isfinite(theta)):
            raise PolicyFileError(f"{where}: invalid policy contents (weights hold NaN or inf)")
        return policy

    def copy(self) -> "XCSFPolicy":
        return XCSFPolicy.from_arrays(self.to_arrays())


# ---------------------------------------------------------------------------------------------------
# Training from episodes
# ---------------------------------------------------------------------------------------------------
def samples_from_episodes(params: ArmParams, settings: PolicySettings, episodes) -> tuple[np.ndarray, np.ndarray]:
    """(X (S, 6), Y (S, 6)): the policy input at each state k < K and the command to imitate there.

    The command is the episode's label (a planner's command at a state someone else visited) when
    the episode has labels, else the command applied (the demonstrator's own).
    """
    feats = Features(params, settings)
    xs, ys = [], []
    for e in episodes:
        k = e.steps if e.labels is None else min(e.steps, e.labels.shape[0])
        if k == 0:
            continue
        y = e.u[:k] if e.labels is None else e.labels[:k]
        xs.append(feats(e.q[:k], e.qd[:k], np.broadcast_to(e.target, (k, 2))))
        ys.append(y)
    if not xs:
        raise ValueError("no samples: the episodes hold no control steps")
    return np.concatenate(xs), np.clip(np.concatenate(ys), 0.0, 1.0)


#: Training profiles. iterations: learning iterations of each member; condense: condensation
#: iterations after them (XCSF.condense); members: learners from independent seeds joined into one
#: population (XCSF.union); population, settings: the XCSF population bound and the input map.
#: "workspace" is the workspace policy's recipe (relative inputs, joint velocities normalised by
#: 2 rad/s so that they span about as much of the input space as the other inputs); see
#: docs/workspace_policy.md for the measurements behind it.
PROFILES = {
    "default": dict(iterations=200_000),
    "paper": dict(iterations=1_000_000),
    "workspace": dict(iterations=400_000, condense=200_000, members=8, population=2000,
                      settings=dict(inputs="relative", error_gain=6.0, velocity_bound=2.0)),
}


def profile_settings(profile: str) -> PolicySettings:
    """The input map a training profile uses (PolicySettings() unless the profile sets one)."""
    if profile not in PROFILES:
        raise ValueError(f"unknown training profile {profile!r} ({', '.join(PROFILES)})")
    return PolicySettings(**PROFILES[profile].get("settings", {}))


def xcsf_params_for(profile: str, max_population: Optional[int] = None) -> XCSFParams:
    """The profile's XCSF settings, with its largest population replaced if max_population is given."""
    if profile == "paper":
        xp = XCSFParams.paper()
    elif profile in PROFILES:
        xp = XCSFParams.default()
        if "population" in PROFILES[profile]:
            xp = dataclasses.replace(xp, max_population=PROFILES[profile]["population"])
    else:
        raise ValueError(f"unknown training profile {profile!r} ({', '.join(PROFILES)})")
    return xp if max_population is None else dataclasses.replace(xp, max_population=int(max_population))


def train_policy(params: ArmParams, episodes, profile: str = "default", iterations: Optional[int] = None,
                 rng: Optional[np.random.Generator] = None, settings: Optional[PolicySettings] = None,
                 progress: Optional[Callable[[int, int], None]] = None,
                 xcsf_params: Optional[XCSFParams] = None, provenance: Optional[dict] = None,
                 condense: Optional[int] = None, members: Optional[int] = None) -> XCSFPolicy:
    """Train a fresh XCSF policy on the (state, command) pairs of the episodes.

    The profile gives the defaults of everything left None: iterations, condense (condensation
    iterations after learning), members (independent learners, each from its own stream of rng,
    joined into one population), the XCSF settings and the input map. progress(i, total) counts
    the iterations of all members together.
    """
    rng = rng if rng is not None else np.random.default_rng(0)
    prof = PROFILES.get(profile)
    if prof is None:
        raise ValueError(f"unknown training profile {profile!r} ({', '.join(PROFILES)})")
    settings = settings or profile_settings(profile)
    X, Y = samples_from_episodes(params, settings, episodes)
    xp = xcsf_params or xcsf_params_for(profile)
    iters = prof["iterations"] if iterations is None else int(iterations)
    n_cond = prof.get("condense", 0) if condense is None else int(condense)
    n_members = prof.get("members", 1) if members is None else int(members)
    if iters < 0 or n_cond < 0 or n_members < 1:
        raise ValueError(f"iterations ({iters}) and condense ({n_cond}) must be >= 0, members "
                         f"({n_members}) >= 1")
    total = n_members * (iters + n_cond)
    streams = [rng] if n_members == 1 else rng.spawn(n_members)
    models = []
    for j, r in enumerate(streams):
        done = j * (iters + n_cond)
        report = None if progress is None else (lambda i, _n, d=done: progress(d + i, total))
        model = XCSF(xp, 6, 6, r)
        model.fit(X, Y, iters, rng=r, progress=report)
        if n_cond:
            model.condense(X, Y, n_cond, rng=r, progress=None if report is None else
                           (lambda i, _n, d=done: progress(d + iters + i, total)))
        models.append(model)
    model = models[0] if n_members == 1 else XCSF.union(models)
    prov = {"profile": profile, "iterations": iters, "condense": n_cond, "members": n_members,
            "samples": int(X.shape[0]), "episodes": len(episodes), **(provenance or {})}
    return XCSFPolicy(model, params, settings, version=1, provenance=prov)
