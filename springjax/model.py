"""SpringModel: semantic parameters → body, by the global or the local mapping (paper §IV).

Training (:meth:`SpringModel.train`), from bodies in correspondence:

1. deformation matrices S of every body (:func:`springjax.deformation_matrices`);
2. the 23 semantic parameters f of every body (:func:`springjax.measure`);
3. PCA of the flattened S (Eq. 1), the global mapping M (Eq. 2) and the local mapping Nᵢ
   with geodesic masks φ (Eqs. 3–4) — :mod:`springjax.mapping`;
4. each mapping is linear in f, and the Poisson decoder is linear in S, so each collapses
   exactly into vertices = f @ Bᵀ + c (:func:`springjax.collapse_linear`): generating a body
   is one small matrix product, differentiable and batched.

Generated bodies are placed on the floor (lowest vertex at y = 0), like the training bodies.
"""

import dataclasses
import tempfile
import time
from collections.abc import Callable, Mapping
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from . import assets, mapping, validate
from . import pose as posing
from ._limits import SETUPS, release_free_memory
from ._pytree import pytree_class, static
from ._typing import AnyArray
from .compile_cache import use_compile_cache
from .dataset import ChunkedDataset, load_dataset
from .deformation import PoissonSolver, collapse_linear, deformation_matrices, evaluate_collapsed, solver_for
from .errors import InputError, ModelError
from .measurements import DEFAULT_DENSITY, MEASUREMENTS, SEMANTIC_PARAMETERS, Measurer, measure, resolve_names
from .population import HEAVIER_SHARE, HEAVIER_WEIGHT, sample_training_population
from .skeleton import skeleton_for
from .store import read_versioned, write_versioned
from .template import Template, load_template
from .units import unit_hint

__all__ = ["MODEL_FORMAT_VERSION", "ModelError", "SpringModel", "default_model_name", "load_default_model"]

# 3: the upper-arm and underbust circumferences count only the section's longest closed piece
# (measurements.Measurement.pieces), so the semantic parameters a model was trained on changed.
# 4: the neck circumference is cut across the neck's middle, no longer horizontally (same reason).
# 5: the measurement table follows ISO 8559-1 / ISO 7250-1: the thigh circumference is the largest
# girth below the crotch and the ankle circumference the smallest above the malleolus (sweeps), so
# the semantic parameters changed again.
# 6: the population's measurement ranges, the hash covers the whole file. 7: the calibrated population.
# 8: the tapes over the shoulder are taut (measure_table.Measurement.taut), so their ranges changed.
# 9: a tape climbs skin that rises steeply a little past its ends (sections._between_ends), so the
# ranges of the tapes changed again.
# 10: a taut tape blends its fan's nearly tied least arcs (measure_plan.shortest), so the taut
# tapes moved where two arcs nearly tie (the template's shoulder length by 1.8 mm, a jump's middle).
# 11: the total crotch length is wide over the seat only and follows the midline between the
# legs (measure_table.Measurement.seat), so its range changed (the template's by -1.7 cm).
# 12: the neck circumference reads the neck's faces within 7 cm of its axis only
# (measure_table.Measurement.reach), so on bodies whose shoulders rise to it the parameter changed.
# 13: the upper arm circumference reads only the faces facing away from the arm's axis
# (measure_table.Measurement.facing_out), so where the arm meets the side the parameter changed.
# 14: the neck base circumference is a taut tape on the neck and the torso, in the planes of the
# skin's normals (measure_table), so the population's ranges changed.
MODEL_FORMAT_VERSION = 14

# Bodies (an even subsample of the training set) whose measurements give the model's ranges.
RANGE_BODIES = 600
# Bodies per block of a training from bodies in memory (a chunked dataset's blocks are its chunks),
# and per call of the measurements and the deformations within a block: a batched call's buffers
# grow with its bodies, so small calls keep a streamed training's memory flat.
_TRAIN_BLOCK = 250
_SUB_BLOCK = 25


def _measured(bodies: np.ndarray, names, template: Template, on_undefined: str = "warn") -> np.ndarray:
    """(n, M) measurements ``names`` (all where ``None``) of ``bodies``, :data:`_SUB_BLOCK`
    bodies per call (``on_undefined`` as :func:`springjax.measure` takes it)."""
    parts = []
    for a in range(0, len(bodies), _SUB_BLOCK):
        m = measure(bodies[a : a + _SUB_BLOCK], names, template=template, on_undefined=on_undefined)
        parts.append(np.stack([np.asarray(x) for x in m.values()], axis=1))
    return np.concatenate(parts)


class _Blocks:
    """The deformations S of a training, block by block: in memory (``folder=None``), or in a
    scratch file in ``folder`` (the system's temporary folder for ``""``), read back one block
    at a time so that they never take memory together."""

    def __init__(self, folder):
        self._memory: list[np.ndarray] | None = [] if folder is None else None
        self._shapes: list[tuple[int, ...]] = []
        self._file = None
        if folder is not None:
            self._file = tempfile.TemporaryFile(dir=str(folder) if folder else None)

    def append(self, block: np.ndarray) -> None:
        if self._memory is not None:
            self._memory.append(block)
        else:
            self._file.write(np.ascontiguousarray(block, np.float32).tobytes())
        self._shapes.append(block.shape)

    def blocks(self):
        """The rows in order, :data:`_SUB_BLOCK` at a time (so that a block's temporaries stay small)."""
        if self._memory is not None:
            for block in self._memory:
                for a in range(0, len(block), _SUB_BLOCK):
                    yield block[a : a + _SUB_BLOCK]
            return
        self._file.seek(0)
        for rows, width in self._shapes:
            for a in range(0, rows, _SUB_BLOCK):
                m = min(_SUB_BLOCK, rows - a)
                yield np.fromfile(self._file, np.float32, count=m * width).reshape(m, width)

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
        self._memory = None


@pytree_class
class SpringModel:
    """The SPRING shape model, a JAX pytree (its arrays are the leaves): pass it through
    ``jit``/``vmap``/``grad`` as an argument.

    Attributes:
        parameter_names: the L = 23 semantic parameters, in Table I order.
        mean_parameters: (L,) mean over the training bodies (metres).
        std_parameters: (L,) their standard deviation.
        cov_parameters: (L, L) their covariance (the fitting prior).
        range_measurements: (2, M) the 1st and 99th percentiles of every measurement (the
            names in ``info["range_names"]``) over the training bodies (up to
            :data:`RANGE_BODIES` of them): what a fit calls ``implausible`` beyond
            (:func:`springjax.fit_measurements`).
        global_basis, global_offset: collapsed global mapping, vertices = f @ B + c.
        local_basis, local_offset: collapsed local mapping.
        pca_basis, pca_offset: collapsed PCA: vertices = β @ B + c (β: PCA coefficients).
        pca_std: (k,) standard deviation of each PCA coefficient over the training bodies.
        global_map: M (k × (L+1)), the PCA coefficients of the global mapping.
        template: the template (static).
        info: training settings and statistics (static).
    """

    mean_parameters: jax.Array
    std_parameters: jax.Array
    cov_parameters: jax.Array
    range_measurements: jax.Array
    global_basis: jax.Array
    global_offset: jax.Array
    local_basis: jax.Array
    local_offset: jax.Array
    pca_basis: jax.Array
    pca_offset: jax.Array
    pca_std: jax.Array
    global_map: jax.Array
    parameter_names: tuple[str, ...] = static()
    template: Template = static()
    info: dict = static()

    # ---- use -------------------------------------------------------------------------------

    def generate(
        self,
        parameters: Float[AnyArray, "*batch L"],
        *,
        mapping: str = "local",
        pose: Float[AnyArray, "*batch 17 3"] | None = None,
        poser: str = "lbs",
    ) -> Float[Array, "*batch V 3"]:
        """Vertices (…, V, 3) for semantic parameters (…, L), metres, standing on y = 0.

        Args:
            parameters: (…, L) values in metres, in :attr:`parameter_names` order.
            mapping: ``"local"`` (the paper's local mapping) or ``"global"``.
            pose: (…, 17, 3) pose parameters (:mod:`springjax.pose`: an axis-angle rotation per
                part about its joint, the root's being the global rotation, and a translation);
                the shaped rest body is posed by linear blend skinning with the rig's weights,
                about its own joints (:meth:`joints`). ``None`` or zeros: the template's A-pose.
                A posed body is not put back on the floor: its translation row places it.
            poser: how a ``pose`` is applied: ``"lbs"``, linear blend skinning of the shaped
                rest body with the rig's weights, about its own joints (:meth:`joints`); or
                ``"scape"``, the paper's route: each triangle's shape deformation turned by its
                part's rotation (blended near the joints) and the vertices found by the
                prefactored Poisson solve (:func:`springjax.pose.scape`).

        Example (``model`` trained or loaded)::

            pose = np.zeros((17, 3))
            pose[5] = [0.0, 0.0, 1.2]  # the left forearm turned 69° about the elbow
            v = model.generate(model.mean_parameters, pose=pose)  # (13380, 3)
        """
        basis, offset = self.linear_map(mapping)
        f = jnp.asarray(parameters)
        if f.shape[-1:] != (len(self.parameter_names),):
            raise ValueError(f"parameters must end in {len(self.parameter_names)} values, got shape {f.shape}")
        if poser not in ("lbs", "scape"):
            raise ValueError(f"poser must be 'lbs' or 'scape', got {poser!r}")
        if not isinstance(f, jax.core.Tracer) and not bool(jnp.isfinite(f).all()):
            raise InputError("parameters contain NaN or Inf values")
        rest = self._decode(f, basis, offset)
        if pose is None:
            return rest
        theta = jnp.asarray(pose, dtype=rest.dtype)
        skeleton = skeleton_for(self.template)
        if poser == "lbs":
            return posing.lbs(skeleton, rest, theta, self._rest_joints(f, basis, offset, rest))
        lead = jnp.broadcast_shapes(rest.shape[:-2], theta.shape[:-2])
        rests = jnp.broadcast_to(rest, (*lead, *rest.shape[-2:])).reshape(-1, *rest.shape[-2:])
        thetas = jnp.broadcast_to(theta, (*lead, 17, 3)).reshape(-1, 17, 3)
        solver = solver_for(self.template)
        out = jax.vmap(lambda v, p: posing.scape(skeleton, self.template, solver, v, p))(rests, thetas)
        return out.reshape(*lead, *rest.shape[-2:])

    def joints(self, vertices: Float[AnyArray, "*batch V 3"]) -> Float[Array, "*batch 16 3"]:
        """Joint centres (…, 16, 3) of bodies in correspondence with the template, in part order.

        J = W V with the fixed sparse regressor of :mod:`springjax.skeleton` (from the MakeHuman
        rig's joint definitions): a joint is a convex combination of the vertices round its part
        boundary, so it moves with the body however it is shaped, posed, moved or scaled.

        Example (``model`` trained or loaded)::

            j = model.joints(model.generate(model.mean_parameters))  # (16, 3)
            elbow = j[model.template.part_index("forearm_l")]
        """
        return skeleton_for(self.template).joints(jnp.asarray(vertices))

    def unpose(
        self, vertices: Float[AnyArray, "*batch V 3"], pose: Float[AnyArray, "*batch 17 3"]
    ) -> Float[Array, "*batch V 3"]:
        """The rest bodies (…, V, 3), in the template's pose, of bodies posed with ``pose``.

        The paper's pose separation for the linear-blend poser: each vertex's blended motion is
        inverted, with the rest joints found as the fixed point of the regressor
        (:func:`springjax.pose.unpose`). ``unpose(generate(f, pose=θ), θ)`` returns
        ``generate(f)``.
        """
        v = jnp.asarray(vertices)
        return posing.unpose(skeleton_for(self.template), v, jnp.asarray(pose, dtype=v.dtype))

    def generate_pca(self, coefficients: Float[AnyArray, "*batch K"]) -> Float[Array, "*batch V 3"]:
        """Vertices (…, V, 3) for PCA coefficients (…, k) (standing on y = 0)."""
        return self._decode(jnp.asarray(coefficients), self.pca_basis, self.pca_offset)

    def _decode(self, f, basis, offset):
        """(f @ B + c) put on the floor (its lowest vertex at y = 0), by :func:`evaluate_collapsed`.

        The lowest vertex is a sole vertex, so the floor height comes from a small product over
        those columns first. For a batch the floor shift rides in the same product,
        [f, −floor] @ [B; e_y] + c (e_y: 1 at every y coordinate), writing the (… × 3V) result
        once instead of twice; a single body shifts the offset instead, f @ B + (c − floor·e_y).
        """
        f = f.astype(basis.dtype)  # the model is float32; mixing dtypes is an error under strict promotion
        soles = self.floor_columns
        floor = jnp.min(f @ basis[:, soles] + offset[soles], axis=-1)
        ey = jnp.zeros_like(offset).at[1::3].set(1.0)
        if f.ndim == 1:  # one body: building the augmented matrix would cost more than it saves
            return evaluate_collapsed(basis, offset - floor * ey, f)
        return evaluate_collapsed(
            jnp.concatenate([basis, ey[None]]), offset, jnp.concatenate([f, -floor[..., None]], -1)
        )

    def _rest_joints(self, f, basis, offset, rest):
        """The joints W·rest (…, 16, 3) of bodies ``rest`` decoded from ``f`` (:meth:`joints`),
        from the parameters.

        The decoder is affine in f and W's rows sum to 1, so J = f @ (B W) + W c − floor·e_y,
        with B W the joints' own (L, 16·3) basis (the regressor applied to each row of B): a
        (…, L) @ (L, 48) product per body instead of a pass over its vertices, and no per-body
        gather under ``vmap``.
        """
        rows = jnp.concatenate([basis, offset[None]]).reshape(basis.shape[0] + 1, -1, 3)
        own = skeleton_for(self.template).joints(rows).reshape(-1, 48)  # [B W; W c]
        f = f.astype(basis.dtype)
        joints = (f @ own[:-1] + own[-1]).reshape(*f.shape[:-1], 16, 3)
        # The floor shift, read back from the decoded body (one vertex column, not a product).
        lowest = (rest[..., 0, 1] - (f @ basis[:, 1] + offset[1]))[..., None]
        return joints.at[..., 1].add(lowest)

    @property
    def floor_columns(self) -> np.ndarray:
        """Columns of the y coordinates of the vertices that can be a body's lowest
        (:attr:`springjax.Template.floor_vertices`), in the flattened (3V,) vertex order."""
        return 3 * self.template.floor_vertices + 1

    def linear_map(self, mapping: str = "local") -> tuple[Float[Array, "L V3"], Float[Array, " V3"]]:
        """The collapsed mapping ``(B, c)``: a body's vertices are ``(f @ B + c).reshape(V, 3)``
        before :meth:`generate` puts it on the floor.

        Args:
            mapping: ``"local"`` (the paper's local mapping) or ``"global"``.
        """
        validate.choice(mapping, "mapping", ("local", "global"))
        if mapping == "local":
            return self.local_basis, self.local_offset
        return self.global_basis, self.global_offset

    def parameters_from_dict(
        self, values: dict[str, float], base: Float[AnyArray, "*batch L"] | None = None
    ) -> Float[Array, "*batch L"]:
        """A parameter vector: ``base`` (default :attr:`mean_parameters`) with ``values`` set."""
        f = jnp.asarray(self.mean_parameters if base is None else base)
        for name, val in values.items():
            f = f.at[..., self._index(name)].set(val)
        return f

    def reshape(
        self,
        parameters: Float[AnyArray, "*batch L"] | None = None,
        changes: Mapping[str, float | int | AnyArray] | None = None,
        *,
        mapping: str = "local",
    ) -> Float[Array, "*batch V 3"]:
        """Regenerate a body with some semantic parameters changed by the given amounts.

        Args:
            parameters: (…, L) the body's parameters (default: the mean body). To reshape a
                body given as vertices, pass ``model.measure(vertices)`` here.
            changes: ``{name: Δ}`` in metres, e.g. ``{"calf_circumference": 0.05}``.
            mapping: ``"local"`` or ``"global"``.
        """
        f = jnp.asarray(self.mean_parameters if parameters is None else parameters)
        delta = jnp.zeros_like(f)
        for name, val in (changes or {}).items():
            if not isinstance(val, jax.core.Tracer):
                _check_change(name, val)
            delta = delta.at[..., self._index(name)].add(val)
        return self.generate(f + delta, mapping=mapping)

    def measure(self, vertices: Float[AnyArray, "*batch V 3"]) -> Float[Array, "*batch L"]:
        """The L semantic parameters (…, L) of bodies (…, V, 3), in :attr:`parameter_names` order."""
        m = measure(vertices, self.parameter_names, template=self.template)
        return jnp.stack([m[n] for n in self.parameter_names], axis=-1)

    def _index(self, name: str) -> int:
        canon = resolve_names(name)[0]
        if canon not in self.parameter_names:
            raise ValueError(
                f"{name!r} is not one of this model's semantic parameters: {', '.join(self.parameter_names)}"
            )
        return self.parameter_names.index(canon)

    # ---- training ------------------------------------------------------------------------------

    def calibrated(self) -> "SpringModel":
        """This model with each mapping re-parametrised so that measure(generate(f)) = f to first
        order at the mean body (beyond the paper).

        A least-squares mapping from parameters to shape does not reproduce its own inputs
        exactly when the shape is measured again: the measurement is not linear in the
        deformations (sections move, hulls change support points), so a +5 cm edit re-measures
        as, e.g., +5.19 cm. With J = ∂ measure(generate(f)) / ∂f at the mean parameters f̄
        (one forward-mode Jacobian), generating from f̄ + J⁻¹ (f − f̄) instead of f makes J the
        identity. For the local mapping J is block-structured by part, so J⁻¹ mixes only
        parameters of the same or adjacent parts and the locality is kept.

        A mapping whose J is ill-conditioned (cond > 10⁴; e.g. a global mapping with fewer PCA
        components than parameters, where J is rank-deficient) is left as it is; ``info``
        records which mappings were calibrated and J's conditioning.
        """
        if self.info.get("calibrated"):
            return self
        fbar = self.mean_parameters
        fields = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        report = {}
        # One compiled program for both mappings, its basis and offset inputs rather than
        # constants: the same program for every model on this template, so the persistent
        # compilation cache serves the next training, in this process or another. It measures
        # with the fast crossing slots alone, as an untraced measure does, and with the wide
        # ones only where a fast section overflowed (its value NaN): half the program of a
        # traced measure, whose every section class holds a fast and a wide branch, and the
        # same J to rounding, since that takes the fast branch wherever it holds (the calibrated
        # local basis of a 50-body float32 model moved by 1.8e-7, its ulps).
        # The set-up that measure() keeps for these names (training's own measuring built it).
        names = resolve_names(self.parameter_names)
        measurer = SETUPS.get("measure", self.template, names, lambda: Measurer(self.template, names))
        programs: dict[str, Callable] = {}

        def jacobian(mode: str, f, b, c) -> tuple[jax.Array, jax.Array]:
            """(J, the measurements) at f, with ``mode``'s crossing slots."""
            if mode not in programs:
                one = measurer.one(mode)

                def measured(f, b, c):
                    m = one(((f @ b) + c).reshape(-1, 3), jnp.asarray(DEFAULT_DENSITY, dtype=c.dtype))
                    return m, m

                programs[mode] = jax.jit(jax.jacfwd(measured, has_aux=True))
            return programs[mode](f, b, c)

        for name in ("global", "local"):
            release_free_memory()  # the first mapping's compiler temporaries, before the second's
            basis, offset = self.linear_map(name)
            jac, values = jacobian("fast", fbar, basis, offset)
            if bool(jnp.isnan(values).any()):
                jac, _ = jacobian("wide", fbar, basis, offset)
            cond = float(np.linalg.cond(np.asarray(jac, dtype=np.float64)))
            err = float(jnp.abs(jac - jnp.eye(len(fbar), dtype=jac.dtype)).max())
            report[name] = {"cond": cond, "max_jacobian_error_before": err, "calibrated": cond < 1e4}
            if cond >= 1e4:
                continue
            jinv = jnp.linalg.inv(jac)
            # v = (f̄ + J⁻¹ (f − f̄)) @ B + c, written as f @ B' + c'.
            fields[f"{name}_basis"] = jinv.T @ basis
            fields[f"{name}_offset"] = offset + (fbar - fbar @ jinv.T) @ basis
        fields["info"] = {**self.info, "calibrated": True, "calibration": report}
        return type(self)(**fields)

    @classmethod
    def train(
        cls,
        bodies,
        *,
        n_components: int = 60,
        epsilon: float = 0.25,
        ridge: float = 1e-8,
        calibrate: bool = True,
        template: Template | None = None,
        scratch: str | Path | None = None,
        on_progress: Callable[[str], None] | None = None,
    ) -> "SpringModel":
        """Train from bodies in correspondence: a :class:`~springjax.Population`, a dataset
        path, a :class:`~springjax.dataset.ChunkedDataset` (or its folder), or an (n, V, 3)
        array.

        The bodies are read once, a block at a time: their semantic parameters, the local
        mapping's normal equations (Σ XᵀX, Σ XᵀS) and the deformations' mean accumulate over
        the blocks, and the PCA is a randomized SVD taken block by block
        (:func:`springjax.mapping.randomized_pca_blocks`). A chunked dataset is streamed: its
        bodies are never all in memory, and its deformations S (0.96 MB per body) are kept in
        a scratch file for the PCA's passes, so memory stays flat in the number of bodies.
        Bodies given in memory keep S in memory. Both give the same model for the same bodies
        (to float32 round-off).

        Args:
            n_components: PCA components k (capped at n − 1).
            epsilon: geodesic threshold ε of the local mapping's masks (metres).
            ridge: relative ridge of the local least squares (see :mod:`springjax.mapping`).
            calibrate: apply :meth:`calibrated` (default): edits then re-measure 1:1 at the mean
                body. ``False`` keeps the paper's plain least-squares mappings.
            scratch: a folder for a chunked dataset's scratch file (default: the system's
                temporary folder); it needs 0.96 MB per body and is removed afterwards.
            on_progress: called with a short message at each stage.
        """
        t = template or load_template()
        say = on_progress or (lambda msg: None)
        if isinstance(bodies, str | Path):
            bodies = load_dataset(bodies)
        if isinstance(bodies, ChunkedDataset):
            n = bodies.n
            source = bodies
            blocks = (np.asarray(c.vertices, dtype=np.float32) for c in bodies.chunks())
        else:
            verts = np.asarray(getattr(bodies, "vertices", bodies), dtype=np.float32)
            if verts.ndim != 3 or verts.shape[1:] != (t.n_vertices, 3):
                raise ValueError(f"bodies must be (n, {t.n_vertices}, 3), got {verts.shape}")
            n = len(verts)
            source = None
            blocks = (verts[a : a + _TRAIN_BLOCK] for a in range(0, n, _TRAIN_BLOCK))
        if n < 10:
            raise ValueError(f"training needs at least 10 bodies, got {n}")
        times = {"measure_s": 0.0, "deformation_s": 0.0}
        step = -(-n // RANGE_BODIES)
        enc = jax.jit(lambda x: deformation_matrices(t, x, check=False))
        # One pass over the bodies, a block at a time: their parameters, the normal equations
        # of the local mapping and the sum of S, and S itself kept (in memory, or for a chunked
        # dataset in a scratch file) for the PCA's passes.
        store = _Blocks(None if source is None else (scratch or ""))
        params_parts, every_parts = [], []
        xtx = np.zeros((len(SEMANTIC_PARAMETERS) + 1,) * 2)
        xts = np.zeros((len(SEMANTIC_PARAMETERS) + 1, t.n_faces * 9))
        s_sum = np.zeros(t.n_faces * 9)
        lo = 0
        try:
            for block in blocks:
                if block.ndim != 3 or block.shape[1:] != (t.n_vertices, 3):
                    raise ValueError(f"bodies must be (n, {t.n_vertices}, 3), got a block of {block.shape}")
                say(f"measuring and deforming bodies {lo}-{lo + len(block)} of {n}")
                t0 = time.perf_counter()
                p = _measured(block, SEMANTIC_PARAMETERS, t)
                if lo == 0:  # each program's compiler temporaries go back before the next compiles
                    release_free_memory()
                picked = block[(-lo) % step :: step]  # every step-th body of the whole set
                if len(picked):
                    every_parts.append(_measured(picked, None, t, "ignore"))
                    if lo == 0:
                        release_free_memory()
                times["measure_s"] += time.perf_counter() - t0
                t0 = time.perf_counter()
                s_block = np.empty((len(block), t.n_faces * 9), dtype=np.float32)
                x = mapping.design_matrix(p)
                xtx += x.T @ x
                for a in range(0, len(block), _SUB_BLOCK):
                    rows = slice(a, a + _SUB_BLOCK)
                    s_block[rows] = np.asarray(enc(jnp.asarray(block[rows]))).reshape(-1, t.n_faces * 9)
                    # in float64, so that the sums do not depend on how the bodies are split
                    xts += x[rows].T @ s_block[rows].astype(np.float64)
                s_sum += s_block.sum(axis=0, dtype=np.float64)
                store.append(s_block)
                params_parts.append(p)
                times["deformation_s"] += time.perf_counter() - t0
                if lo == 0:
                    release_free_memory()
                lo += len(block)
            params = np.concatenate(params_parts)
            every = np.concatenate(every_parts)
            t0 = time.perf_counter()
            say("local mapping")
            phi = mapping.geodesic_mask(t, epsilon)
            local_n = mapping.fit_local_normal(xtx, xts, phi, ridge=ridge)
            times["local_s"] = time.perf_counter() - t0
            t0 = time.perf_counter()
            say("PCA")
            mean_s = (s_sum / n).astype(np.float32)
            comps, coeffs, sing = mapping.randomized_pca_blocks(store.blocks, n, mean_s, n_components)
        finally:
            store.close()
        k = comps.shape[1]
        gmap = mapping.fit_global(params, coeffs)
        times["pca_global_s"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        release_free_memory()
        say("collapsing the mappings")
        solver = PoissonSolver(t)
        f3 = (t.n_faces, 3, 3)
        # Global: S(f) = U (M [f; 1]) + μ  -> basis_l = U M[:, l], offset = U M[:, L] + μ
        g_dirs = (comps @ gmap.astype(np.float32)).T  # (L+1, 9F)
        gb, gc = collapse_linear(solver, g_dirs[:-1].reshape(-1, *f3), (g_dirs[-1] + mean_s).reshape(f3))
        # Local: S_i(f) = N_i (φ_i ⊙ [f; 1])  -> basis_l[i] = N_i[:, l] φ_il, offset[i] = N_i[:, L]
        masked = local_n * phi[:, None, :]  # (F, 9, L+1)
        l_dirs = np.moveaxis(masked, 2, 0).astype(np.float32)  # (L+1, F, 9)
        lb, lc = collapse_linear(solver, l_dirs[:-1].reshape(-1, *f3), l_dirs[-1].reshape(f3))
        pb, pc = collapse_linear(solver, comps.T.reshape(-1, *f3), mean_s.reshape(f3))
        times["collapse_s"] = time.perf_counter() - t0
        info = {
            "n_bodies": n,
            "n_components": int(k),
            "epsilon": float(epsilon),
            "ridge": float(ridge),
            "explained_variance": float((sing**2).sum()),
            "times": times,
            "mask_density": float(phi[:, :-1].mean()),
            "range_names": list(MEASUREMENTS),
        }
        f32 = jnp.float32
        model = cls(
            mean_parameters=jnp.asarray(params.mean(axis=0), f32),
            std_parameters=jnp.asarray(params.std(axis=0), f32),
            cov_parameters=jnp.asarray(np.cov(params.T), f32),
            range_measurements=jnp.asarray(np.nanpercentile(every, [1, 99], axis=0), f32),
            global_basis=jnp.asarray(gb, f32),
            global_offset=jnp.asarray(gc, f32),
            local_basis=jnp.asarray(lb, f32),
            local_offset=jnp.asarray(lc, f32),
            pca_basis=jnp.asarray(pb, f32),
            pca_offset=jnp.asarray(pc, f32),
            pca_std=jnp.asarray(coeffs.std(axis=0), f32),
            global_map=jnp.asarray(gmap, f32),
            parameter_names=SEMANTIC_PARAMETERS,
            template=t,
            info=info,
        )
        if calibrate:
            release_free_memory()
            say("calibrating")
            model = model.calibrated()
        return model

    # ---- files ---------------------------------------------------------------------------------

    _ARRAYS = (
        "mean_parameters",
        "std_parameters",
        "cov_parameters",
        "range_measurements",
        "global_basis",
        "global_offset",
        "local_basis",
        "local_offset",
        "pca_basis",
        "pca_offset",
        "pca_std",
        "global_map",
    )

    def save(self, path: str | Path) -> Path:
        """Write the model as a versioned ``.npz`` (atomically; arrays hashed)."""
        arrays = {k: np.asarray(getattr(self, k)) for k in self._ARRAYS}
        meta = {
            "format": "springjax-model",
            "version": MODEL_FORMAT_VERSION,
            "parameter_names": list(self.parameter_names),
            "n_vertices": self.template.n_vertices,
            "info": self.info,
        }
        return write_versioned(path, arrays, meta, hash_key="sha256")

    @classmethod
    def load(cls, path: str | Path, *, template: Template | None = None) -> "SpringModel":
        """Read a model written by :meth:`save`, checking format, version, shapes and hash."""
        meta, arrays = read_versioned(
            path,
            format="springjax-model",
            version=MODEL_FORMAT_VERSION,
            error=ModelError,
            what="springjax model (damaged?)",
            missing="no model file at {path}; train one with `springjax train --out {path}`",
            outdated="Retrain it with `springjax train`.",
            required=("n_vertices", "parameter_names", "info"),
        )
        lacking = [k for k in cls._ARRAYS if k not in arrays]
        if lacking:
            raise ModelError(f"{path} is not a readable springjax model: it lacks the arrays {lacking}")
        if tuple(meta["parameter_names"]) != SEMANTIC_PARAMETERS:
            raise ModelError(
                f"{path} names its parameters {meta['parameter_names']}, not springjax's {list(SEMANTIC_PARAMETERS)}"
            )
        t = template or load_template()
        if meta["n_vertices"] != t.n_vertices or arrays["local_basis"].shape[1] != 3 * t.n_vertices:
            raise ModelError(f"{path} was trained for a template of {meta['n_vertices']} vertices, not {t.n_vertices}")
        return cls(
            # device_put, not jnp.asarray: the latter traces and compiles (or loads) a small
            # conversion program for each array's shape, in every process that loads a model.
            **{k: jax.device_put(arrays[k]) for k in cls._ARRAYS},
            parameter_names=tuple(meta["parameter_names"]),
            template=t,
            info=meta["info"],
        )


def _check_change(name: str, value) -> None:
    """A reshape's change must be finite metres: more than 1 m is a wrong unit, not an edit."""
    try:
        size = np.abs(np.asarray(value, dtype=np.float64))
    except (TypeError, ValueError) as err:
        raise InputError(f"the change of {name!r} must be a number in metres, got {value!r}") from err
    if not np.isfinite(size).all():
        raise InputError(f"the change of {name!r} must be a finite number in metres, got {value!r}")
    if (size > 1.0).any():
        biggest = float(size.max())
        hint = unit_hint(biggest, "m") or " No body part changes that much."
        raise InputError(f"the change of {name!r} is {biggest:g} m.{hint}")


AFTER_BUILD: list[Callable[["SpringModel", Callable[[str], None]], None]] = []
"""Called as ``hook(model, say)`` right after :func:`load_default_model` has built and saved
the default model: :mod:`springjax.fitting` adds compiling its fit programs there, so that a
user's first fit loads them instead of compiling them."""


def default_model_name(n: int = 3000, seed: int = 0) -> str:
    """The file name of the default model of ``n`` bodies and ``seed`` in the springjax cache.

    It names what the model is trained on, so a model of other bodies is never read for it: the
    bodies, the seed, the heavier share and its weight variable's mean and sd, and the format.

    Example:
        >>> default_model_name(3000, 0)  # doctest: +ELLIPSIS
        'model-default-n3000-s0-h20w1.4-0.3-v...npz'
    """
    mix = f"h{round(100 * HEAVIER_SHARE)}w{HEAVIER_WEIGHT[0]:g}-{HEAVIER_WEIGHT[1]:g}"
    return f"model-default-n{n}-s{seed}-{mix}-v{MODEL_FORMAT_VERSION}.npz"


def _build_default(n: int, seed: int, on_progress: Callable[[str], None] | None = None) -> SpringModel:
    """The default model's training, in float32 whatever the caller's ``jax_enable_x64``: the
    cached file is then the same to the bit whichever process builds it first (a float64
    process, such as ``benchmarks/measurements.py``, trained a model whose local mapping differed
    by up to 0.02 from a float32 process's, and fits on it by a body or two in 200)."""
    with jax.enable_x64(False):
        return SpringModel.train(sample_training_population(n, seed=seed), on_progress=on_progress)


def load_default_model(
    *, n: int = 3000, seed: int = 0, on_progress: Callable[[str], None] | None = None
) -> SpringModel:
    """The default model: trained once on ``sample_training_population(n, seed=seed)`` and cached.

    Its bodies are the calibrated population with a share of them heavier
    (:func:`springjax.population.sample_training_population`): the people whose measurements
    are fitted are broader and heavier than the survey the sampler follows, and a model that
    has not seen such bodies fits them worse and flags more of them implausible.

    The file lives in the springjax cache (:func:`default_model_name`); later calls load it in
    well under a second. Building it also compiles the programs of a first fit
    (:data:`AFTER_BUILD`). Loading it also turns on JAX's persistent compilation cache
    (:func:`springjax.compile_cache.use_compile_cache`), so the programs a first fit or
    measure compiles are loaded, not compiled, by the next process.
    """
    use_compile_cache()
    path = assets.cache_dir() / default_model_name(n, seed)
    if path.is_file():
        try:
            return SpringModel.load(path)
        except ModelError:
            pass  # damaged or stale: rebuild below
    say = on_progress or (lambda msg: None)
    say(f"sampling the default model's bodies ({n}, seed {seed}, {HEAVIER_SHARE:.0%} of them heavier)")
    model = _build_default(n, seed, on_progress)
    model.save(path)
    for hook in AFTER_BUILD:
        hook(model, say)
    return model
