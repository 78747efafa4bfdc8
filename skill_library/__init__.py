"""Load and run exported DIAYN skill bundles with numpy + onnxruntime (no torch, no warp)."""

from skill_library.bundle import SCHEMA, SUPPORTED_SCHEMA_VERSIONS, BundleError
from skill_library.library import SkillLibrary
from skill_library.options import SkillOptionEnv, run_skill

__all__ = ["SCHEMA", "SUPPORTED_SCHEMA_VERSIONS", "BundleError", "SkillLibrary", "SkillOptionEnv", "run_skill"]
