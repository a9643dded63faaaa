"""The banks ``posebank eval`` serves: built the service's way from the dataset's meshes, cached under
``cache/banks`` by model, mesh and template set, and the meshes the refinement renders."""

from __future__ import annotations

import hashlib
import json
import logging
import time
from pathlib import Path
from typing import TYPE_CHECKING

from model_export import bop
from service.engine.match.bank import BANK_FORMAT_VERSION, CompactBank, TemplateBank, load_bank, save_bank
from service.engine.render.renderer import RENDERER_VERSION
from service.engine.render.templates import TemplateSpec
from service.errors import BankMismatch, InvalidInput

logger = logging.getLogger(__name__)

if TYPE_CHECKING:
    from model_export.evaluate import EvalConfig


def dataset_mesh_source(dataset_dir: Path):
    """The engine's ``mesh_source`` for a BOP dataset's objects (ids as the banks are served: str(obj_id)):
    the mesh its bank was rendered from, which the render-and-compare refinement renders."""
    from service.engine.render.mesh import load_mesh

    def mesh_of(object_id: str):
        return load_mesh(bop.mesh_path(dataset_dir, int(object_id)), units="mm", name=f"obj_{int(object_id):06d}")
    return mesh_of


def file_sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            digest.update(chunk)
    return digest.hexdigest()


def bank_cache_path(cache_dir: Path, model_hash: str, obj_id: int, mesh_sha256: str, spec: TemplateSpec) -> Path:
    """``cache_dir/<model hash[:16]>/obj_<id>-<key>.npz``, key = hash of (model, mesh bytes, spec, bank format,
    renderer version)."""
    key = json.dumps({"model": model_hash, "mesh": mesh_sha256, "spec": spec.to_dict(),
                      "bank_format": BANK_FORMAT_VERSION, "renderer": RENDERER_VERSION}, sort_keys=True)
    digest = hashlib.sha256(key.encode()).hexdigest()[:16]
    return cache_dir / model_hash[:16] / f"obj_{obj_id:06d}-{digest}.npz"


def load_or_build_bank(engine, dataset_dir: Path, obj_id: int, spec: TemplateSpec, cache_dir: Path | None,
                       worker_factory, rebuild: bool = False) -> tuple[TemplateBank | CompactBank, dict]:
    """One object's bank from the cache, or built the service's way (``load_mesh`` → ``build_bank``) and cached.

    Returns:
        (bank, info) with info = {templates, cached, load_s | build_s, render_s, embed_s, path}.
    """
    from service.engine.render.mesh import load_mesh

    path_mesh = bop.mesh_path(dataset_dir, obj_id)
    spec = TemplateSpec(**{**spec.to_dict(), "crop_size": engine.model.input_size})  # what build_bank uses
    cache_path = None
    if cache_dir is not None:
        cache_path = bank_cache_path(cache_dir, engine.model.hash, obj_id, file_sha256(path_mesh), spec)
        if cache_path.is_file() and not rebuild:
            started = time.perf_counter()
            try:
                bank = load_bank(cache_path, expected_model_hash=engine.model.hash)
            except (BankMismatch, InvalidInput) as exc:
                logger.warning("ignoring cached bank %s: %s", cache_path, exc)
            else:
                return bank, {"templates": len(bank), "cached": True, "path": str(cache_path),
                              "load_s": round(time.perf_counter() - started, 3),
                              "build_s": bank.meta.get("build_s"), "render_s": bank.meta.get("render_s"),
                              "embed_s": bank.meta.get("embed_s")}
    started = time.perf_counter()
    mesh = load_mesh(path_mesh, units="mm", name=f"obj_{obj_id:06d}")
    bank, _ = engine.build_bank(mesh, spec, worker_factory())
    build_s = round(time.perf_counter() - started, 3)
    bank.meta["build_s"] = build_s
    bank.meta["object"] = {"dataset": str(dataset_dir), "obj_id": obj_id}
    if cache_path is not None:
        save_bank(cache_path, bank)
    logger.info("object %d: %d templates built in %.1fs", obj_id, len(bank), build_s)
    return bank, {"templates": len(bank), "cached": False, "path": None if cache_path is None else str(cache_path),
                  "build_s": build_s, "render_s": bank.meta.get("render_s"), "embed_s": bank.meta.get("embed_s")}


def serve_dataset_banks(engine, dataset: Path, objects: list[int], spec: TemplateSpec, config: EvalConfig,
                        workers: LazyRenderWorker) -> dict[str, dict]:
    """Each object's bank from the cache or built (``load_or_build_bank``), served by ``engine`` under its id;
    ``workers`` is closed after. Returns each object's ``load_or_build_bank`` info."""
    banks: dict[str, dict] = {}
    try:
        for obj_id in objects:
            bank, info = load_or_build_bank(engine, dataset, obj_id, spec, config.cache_dir, workers,
                                            config.rebuild_banks)
            engine.add_bank(str(obj_id), f"obj_{obj_id:06d}", bank)
            banks[str(obj_id)] = info
    finally:
        workers.close()
    return banks


class LazyRenderWorker:
    """Creates one RenderWorker on first use (a fully cached run never starts a GL context)."""

    def __init__(self, backend: str, worker=None):
        self.backend = backend
        self.worker = worker
        self.owned = False

    def __call__(self):
        if self.worker is None:
            from service.engine.render.renderer import RenderWorker

            self.worker = RenderWorker(backend=self.backend)
            self.owned = True
        return self.worker

    def close(self) -> None:
        if self.owned and self.worker is not None:
            self.worker.close()
