"""Which ONNX Runtime execution providers the feature model runs on (``Settings.ort_providers``).

ONNX Runtime tries the providers of a session in order and runs each node on the first that has a kernel for it,
so the list is a preference: ``CUDAExecutionProvider,CPUExecutionProvider`` runs on the GPU what it can.
A provider is only there when the onnxruntime package that is installed was built with it (``onnxruntime-gpu``
for CUDA and TensorRT, ``onnxruntime-openvino`` for OpenVINO; the plain ``onnxruntime`` wheel has CPU only).
``resolve_providers`` keeps the requested ones that are installed, in order, and says what it dropped; with
``required`` it refuses instead.
"""

from __future__ import annotations

from dataclasses import dataclass

from service.errors import ModelError

CPU = "CPUExecutionProvider"


@dataclass(frozen=True)
class ProviderChoice:
    """The providers a session is given (``providers``, CPU always last as the fallback) and the requested ones
    that are not installed (``missing``)."""

    providers: list[str]
    missing: list[str]

    def message(self, available: list[str]) -> str | None:
        """The start-up line about what was dropped, or None when every requested provider is installed."""
        if not self.missing:
            return None
        return (f"ONNX Runtime execution provider(s) {', '.join(self.missing)} not installed (available: "
                f"{', '.join(available)}); running on {', '.join(self.providers)}")


def resolve_providers(requested: list[str], available: list[str], required: bool = False) -> ProviderChoice:
    """The installed ones of ``requested``, in order, then CPU if it is not among them.

    Raises ModelError when ``requested`` is empty, or, with ``required``, when one of them is not installed (the
    message names what is installed)."""
    if not requested:
        raise ModelError("ort_providers is empty: name at least one ONNX Runtime execution provider, e.g. "
                         f"{CPU}")
    missing = [name for name in requested if name not in available]
    if missing and required:
        raise ModelError(f"ONNX Runtime execution provider(s) {', '.join(missing)} requested and not installed "
                         f"(available: {', '.join(available)}); install the onnxruntime build that has them "
                         "(README: Set up), or unset POSEBANK_ORT_PROVIDERS_REQUIRED to fall back")
    kept = [name for name in dict.fromkeys(requested) if name in available]
    if CPU not in kept:
        kept.append(CPU)
    return ProviderChoice(kept, missing)
