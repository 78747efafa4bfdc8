"""The facts of the skill-bundle format, in one place: the writer (diayn_warp.bundle) and the reader
(skill_library.bundle) both import them. Plain Python: no torch, no warp, no onnx.
"""

SCHEMA = "diayn-warp.skills"
SCHEMA_VERSION = 2  # what diayn-warp writes; 2: twin-critic tensors stacked per layer (1: critic.q1.*, critic.q2.*)
SUPPORTED_SCHEMA_VERSIONS = (1, 2)  # they differ only in weights.safetensors' critics, which skill_library never reads

MANIFEST = "manifest.json"
POLICY = "policy.onnx"
DISCRIMINATOR = "discriminator.onnx"
WEIGHTS = "weights.safetensors"
MODEL_FILES = (POLICY, DISCRIMINATOR, WEIGHTS)
BUNDLE_FILES = (MANIFEST, *MODEL_FILES)  # all a bundle holds

# The models' inputs and outputs, and their element types as the manifest states them for readers in other languages.
POLICY_INPUTS = ("obs", "skill")
POLICY_OUTPUTS = ("action", "mean", "log_std")
DISCRIMINATOR_INPUTS = ("features",)
DISCRIMINATOR_OUTPUTS = ("logits",)
POLICY_DTYPES = {"obs": "float32", "skill": "int64", "action": "float32", "mean": "float32", "log_std": "float32"}
DISCRIMINATOR_DTYPES = {"features": "float32", "logits": "float32"}

OPSET = 18  # the ONNX opset the models are exported at
IR_VERSION = 10  # the ONNX IR version they are written at: accepted by onnxruntime >= 1.18 (1.16 and 1.17 read IR <= 9)
