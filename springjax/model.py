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
import functools
import hashlib
import io
import json
import time
import zipfile
from collections.abc import Callable
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from . import mapping
from .deformation import PoissonSolver, collapse_linear, deformation_matrices
from .io import atomic_write_bytes
from .measurements import SEMANTIC_PARAMETERS, measure, resolve_names
from .template import Template, load_template

__all__ = ["MODEL_FORMAT_VERSION", "ModelError", "SpringModel", "load_default_model"]

# 3: the upper-arm and underbust circumferences count only the section's longest closed piece
# (measurements.Measurement.pieces), so the semantic parameters a model was trained on changed.
# 4: the neck circumference is cut across the neck's middle, no longer horizontally (same reason).
MODEL_FORMAT_VERSION = 4


class ModelError(ValueError):
    """A model file is missing, damaged, from another version, or for another template."""


class SpringModel(eqx.Module):
    """The SPRING shape model (an equinox module: pass it through ``jit``/``vmap``/``grad``).

    Attributes:
        parameter_names: the L = 23 semantic parameters, in Table I order.
        mean_parameters: (L,) mean over the training bodies (metres).
        std_parameters: (L,) their standard deviation.
        cov_parameters: (L, L) their covariance (the fitting prior).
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
    global_basis: jax.Array
    global_offset: jax.Array
    local_basis: jax.Array
    local_offset: jax.Array
    pca_basis: jax.Array
    pca_offset: jax.Array
    pca_std: jax.Array
    global_map: jax.Array
    parameter_names: tuple[str, ...] = eqx.field(static=True)
    template: Template = eqx.field(static=True)
    info: dict = eqx.field(static=True)

    # ---- use -------------------------------------------------------------------------------

    def generate(self, parameters, *, mapping: str = "local") -> jax.Array:
        """Vertices (…, V, 3) for semantic parameters (…, L), metres, standing on y = 0.

        Args:
            parameters: (…, L) values in metres, in :attr:`parameter_names` order.
            mapping: ``"local"`` (the paper's local mapping) or ``"global"``.
        """
        basis, offset = self._maps(mapping)
        f = jnp.asarray(parameters)
        if f.shape[-1:] != (len(self.parameter_names),):
            raise ValueError(f"parameters must end in {len(self.parameter_names)} values, got shape {f.shape}")
        return self._decode(f, basis, offset)

    def generate_pca(self, coefficients) -> jax.Array:
        """Vertices (…, V, 3) for PCA coefficients (…, k) (standing on y = 0)."""
        return self._decode(jnp.asarray(coefficients), self.pca_basis, self.pca_offset)

    def _decode(self, f, basis, offset):
        """(f @ B + c), put on the floor, as one matrix product.

        The lowest vertex is a sole vertex, so the floor height comes from a small product over
        those columns first; the full product then takes [f, 1, −floor] @ [B; c; e_y] (e_y: 1 at
        every y coordinate), writing the (… × 3V) result once instead of in three passes
        (for batches: 1,000 bodies 145 → 49 ms; a single body takes the plain product).
        """
        f = f.astype(basis.dtype)  # the model is float32; mixing dtypes is an error under strict promotion
        soles = self._sole_columns()
        floor = jnp.min(f @ basis[:, soles] + offset[soles], axis=-1)
        ey = jnp.zeros_like(offset).at[1::3].set(1.0)
        if f.ndim == 1:  # one body: building the augmented matrix would cost more than it saves
            return (f @ basis + offset - floor * ey).reshape(-1, 3)
        lead = f.shape[:-1]
        flat = f.reshape(-1, f.shape[-1]).astype(basis.dtype)
        x = jnp.concatenate([flat, jnp.ones_like(flat[:, :1]), -floor.reshape(-1, 1).astype(basis.dtype)], axis=1)
        out = x @ jnp.concatenate([basis, offset[None], ey[None]], axis=0)
        return out.reshape(*lead, -1, 3)

    def _sole_columns(self) -> np.ndarray:
        """y-coordinate columns of the vertices that can be lowest (the soles and the toes)."""
        return _sole_columns(self.template)

    def parameters_from_dict(self, values: dict[str, float], base=None) -> jax.Array:
        """A parameter vector: ``base`` (default :attr:`mean_parameters`) with ``values`` set."""
        f = jnp.asarray(self.mean_parameters if base is None else base)
        for name, val in values.items():
            f = f.at[..., self._index(name)].set(val)
        return f

    def reshape(self, parameters=None, changes: dict[str, float] | None = None, *, mapping: str = "local") -> jax.Array:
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
            delta = delta.at[..., self._index(name)].add(val)
        return self.generate(f + delta, mapping=mapping)

    def measure(self, vertices) -> jax.Array:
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

    def _maps(self, mapping_name: str):
        if mapping_name == "local":
            return self.local_basis, self.local_offset
        if mapping_name == "global":
            return self.global_basis, self.global_offset
        raise ValueError(f"mapping must be 'local' or 'global', got {mapping_name!r}")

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
        for name in ("global", "local"):
            basis, offset = self._maps(name)
            jac = jax.jacfwd(lambda f, b=basis, c=offset: self.measure(((f @ b) + c).reshape(-1, 3)))(fbar)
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
        on_progress: Callable[[str], None] | None = None,
    ) -> "SpringModel":
        """Train from bodies in correspondence: a :class:`~springjax.Population`, a dataset
        path, or an (n, V, 3) array.

        Args:
            n_components: PCA components k (capped at n − 1).
            epsilon: geodesic threshold ε of the local mapping's masks (metres).
            ridge: relative ridge of the local least squares (see :mod:`springjax.mapping`).
            calibrate: apply :meth:`calibrated` (default): edits then re-measure 1:1 at the mean
                body. ``False`` keeps the paper's plain least-squares mappings.
            on_progress: called with a short message at each stage.
        """
        t = template or load_template()
        say = on_progress or (lambda msg: None)
        if isinstance(bodies, str | Path):
            from .dataset import load_dataset

            bodies = load_dataset(bodies)[0]
        verts = np.asarray(getattr(bodies, "vertices", bodies), dtype=np.float32)
        if verts.ndim != 3 or verts.shape[1:] != (t.n_vertices, 3):
            raise ValueError(f"bodies must be (n, {t.n_vertices}, 3), got {verts.shape}")
        n = len(verts)
        if n < 10:
            raise ValueError(f"training needs at least 10 bodies, got {n}")
        times = {}
        t0 = time.perf_counter()
        say(f"measuring {n} bodies")
        params = np.asarray(jnp.stack([v for v in measure(verts, SEMANTIC_PARAMETERS, template=t).values()], axis=1))
        times["measure_s"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        say("deformation matrices")
        enc = jax.jit(lambda x: deformation_matrices(t, x, check=False))
        s = np.empty((n, t.n_faces * 9), dtype=np.float32)
        for a in range(0, n, 100):
            s[a : a + 100] = np.asarray(enc(jnp.asarray(verts[a : a + 100]))).reshape(-1, t.n_faces * 9)
        times["deformation_s"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        say("local mapping")
        phi = mapping.geodesic_mask(t, epsilon)
        local_n = mapping.fit_local(params, s.reshape(n, t.n_faces, 9), phi, ridge=ridge)
        times["local_s"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        say("PCA")
        mean_s, comps, coeffs, sing = mapping.randomized_pca(s, n_components)  # centres s in place
        del s
        k = comps.shape[1]
        gmap = mapping.fit_global(params, coeffs)
        times["pca_global_s"] = time.perf_counter() - t0
        t0 = time.perf_counter()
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
        }
        f32 = jnp.float32
        model = cls(
            mean_parameters=jnp.asarray(params.mean(axis=0), f32),
            std_parameters=jnp.asarray(params.std(axis=0), f32),
            cov_parameters=jnp.asarray(np.cov(params.T), f32),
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
            say("calibrating")
            model = model.calibrated()
        return model

    # ---- files ---------------------------------------------------------------------------------

    _ARRAYS = (
        "mean_parameters",
        "std_parameters",
        "cov_parameters",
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
        digest = hashlib.sha256(b"".join(np.ascontiguousarray(arrays[k]).tobytes() for k in self._ARRAYS))
        meta = {
            "format": "springjax-model",
            "version": MODEL_FORMAT_VERSION,
            "parameter_names": list(self.parameter_names),
            "n_vertices": self.template.n_vertices,
            "info": self.info,
            "sha256": digest.hexdigest(),
        }
        buf = io.BytesIO()
        np.savez(buf, meta=np.array(json.dumps(meta)), **arrays)
        return atomic_write_bytes(path, buf.getvalue())

    @classmethod
    def load(cls, path: str | Path, *, template: Template | None = None) -> "SpringModel":
        """Read a model written by :meth:`save`, checking format, version, shapes and hash."""
        path = Path(path)
        if not path.is_file():
            raise ModelError(f"no model file at {path}; train one with `springjax train --out {path}`")
        try:
            with open(path, "rb") as fh, np.load(fh, allow_pickle=False) as z:
                meta = json.loads(str(z["meta"]))
                arrays = {k: z[k] for k in cls._ARRAYS}
        except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as err:
            raise ModelError(f"{path} is not a readable springjax model (damaged?): {err}") from err
        if meta.get("format") != "springjax-model" or meta.get("version") != MODEL_FORMAT_VERSION:
            raise ModelError(
                f"{path} is model format {meta.get('format')!r} version {meta.get('version')}; this springjax "
                f"reads version {MODEL_FORMAT_VERSION}. Retrain it with `springjax train`."
            )
        t = template or load_template()
        if meta["n_vertices"] != t.n_vertices or arrays["local_basis"].shape[1] != 3 * t.n_vertices:
            raise ModelError(f"{path} was trained for a template of {meta['n_vertices']} vertices, not {t.n_vertices}")
        digest = hashlib.sha256(b"".join(np.ascontiguousarray(arrays[k]).tobytes() for k in cls._ARRAYS))
        if digest.hexdigest() != meta["sha256"]:
            raise ModelError(f"{path}: array data does not match its recorded hash (damaged file)")
        return cls(
            **{k: jnp.asarray(v) for k, v in arrays.items()},
            parameter_names=tuple(meta["parameter_names"]),
            template=t,
            info=meta["info"],
        )


@functools.cache
def _sole_columns(t: Template) -> np.ndarray:
    """Computed once per template: every eager ``generate`` call needs it."""
    feet = np.flatnonzero(np.isin(t.vertex_parts, [t.part_index("foot_l"), t.part_index("foot_r")]))
    low = feet[t.vertices[feet, 1] < 0.03]
    return 3 * low + 1


def load_default_model(
    *, n: int = 3000, seed: int = 0, on_progress: Callable[[str], None] | None = None
) -> SpringModel:
    """The default model: trained once on ``sample_population(n, seed)`` and cached.

    The file lives in the springjax cache (``model-default-n{n}-s{seed}-v{version}.npz``);
    later calls load it in well under a second.
    """
    from . import assets
    from .population import sample_population

    path = assets.cache_dir() / f"model-default-n{n}-s{seed}-v{MODEL_FORMAT_VERSION}.npz"
    if path.is_file():
        try:
            return SpringModel.load(path)
        except ModelError:
            pass  # damaged or stale: rebuild below
    say = on_progress or (lambda msg: None)
    say(f"sampling the default population ({n} bodies, seed {seed})")
    pop = sample_population(n, seed=seed)
    model = SpringModel.train(pop, on_progress=on_progress)
    del pop
    model.save(path)
    return model
