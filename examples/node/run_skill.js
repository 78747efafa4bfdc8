#!/usr/bin/env node
// Run one skill of a diayn-warp bundle on observations from a JSON file.
//
//   ONNXRUNTIME_NODE_INSTALL=skip npm install       (once; the CPU binaries ship in the package)
//                                                   (README.md beside this file)
//   node run_skill.js BUNDLE.skills SKILL OBS.json  (OBS.json: [[...obs_dim numbers], ...])
//
// Prints {"skill": K, "actions": [[...act_dim numbers], ...]}. The obs/action layout comes from
// manifest.json, exactly as the Python skill_library reads it.
"use strict";
const fs = require("fs");
const path = require("path");
const crypto = require("crypto");
const ort = require("onnxruntime-node");

function fail(message) {
  process.stderr.write(`run_skill: error: ${message}\n`);
  process.exit(2);
}

async function main() {
  const [bundle, skillArg, obsFile] = process.argv.slice(2);
  if (!bundle || skillArg === undefined || !obsFile) fail("usage: node run_skill.js BUNDLE.skills SKILL OBS.json");
  const manifestPath = path.join(bundle, "manifest.json");
  if (!fs.existsSync(manifestPath)) fail(`${manifestPath} not found (pass an unzipped NAME.skills directory)`);
  const manifest = JSON.parse(fs.readFileSync(manifestPath, "utf8"));
  if (manifest.schema !== "diayn-warp.skills" || ![1, 2].includes(manifest.schema_version)) {
    fail(`unsupported bundle schema ${manifest.schema} v${manifest.schema_version}`);
  }
  if (typeof manifest.files !== "object" || manifest.files === null) fail("manifest.json lists no files; export the bundle again");
  const policyPath = path.join(bundle, "policy.onnx");
  const digest = crypto.createHash("sha256").update(fs.readFileSync(policyPath)).digest("hex");
  if (digest !== manifest.files["policy.onnx"]) fail("policy.onnx does not match its sha256 in manifest.json");

  const obsDim = manifest.observation.dim;
  const actDim = manifest.action.dim;
  // A whole number only: parseInt would read "1.9" or "2abc" as another skill.
  if (!/^\d+$/.test(skillArg)) fail(`skill must be a whole number in [0, ${manifest.skills.count}) (got ${skillArg})`);
  const skill = Number(skillArg);
  if (!(skill < manifest.skills.count)) fail(`skill must lie in [0, ${manifest.skills.count}) (got ${skill})`);
  const rows = JSON.parse(fs.readFileSync(obsFile, "utf8"));
  // A string or null would become NaN (printed as null actions), an object a TypeError: refuse them instead.
  const isRow = (r) => Array.isArray(r) && r.length === obsDim && r.every((x) => typeof x === "number" && Number.isFinite(x));
  if (!Array.isArray(rows) || rows.length === 0 || !rows.every(isRow)) {
    fail(`${obsFile}: expected a non-empty list of observations, each a list of ${obsDim} finite numbers`);
  }

  // The inputs' element types as the manifest states them (bundles before they were stated: these same ones).
  const dtypes = (manifest.policy && manifest.policy.dtypes) || { obs: "float32", skill: "int64" };
  if (dtypes.obs !== "float32" || dtypes.skill !== "int64") {
    fail(`policy inputs of dtypes obs ${dtypes.obs}, skill ${dtypes.skill}: this program feeds float32 and int64`);
  }
  const session = await ort.InferenceSession.create(policyPath, { executionProviders: ["cpu"] });
  const obs = new ort.Tensor(dtypes.obs, Float32Array.from(rows.flat()), [rows.length, obsDim]);
  const skills = new ort.Tensor(dtypes.skill, BigInt64Array.from(rows.map(() => BigInt(skill))), [rows.length]);
  const { action } = await session.run({ obs, skill: skills }, ["action"]);
  const actions = [];
  for (let i = 0; i < rows.length; i++) actions.push(Array.from(action.data.slice(i * actDim, (i + 1) * actDim)));
  process.stdout.write(JSON.stringify({ skill, actions }) + "\n");
}

main().catch((err) => fail(err.message));
