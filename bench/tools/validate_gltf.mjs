// Validate glTF/GLB files with the Khronos glTF-Validator (npm `gltf-validator`, installed into
// bench/tools by .ci/run). Prints one JSON line per file: its error, warning, info and hint
// counts and every message above hints. Usage: node validate_gltf.mjs FILE...
import { readFile } from "node:fs/promises";
import { createRequire } from "node:module";
const require = createRequire(import.meta.url);
const validator = require("gltf-validator");

for (const path of process.argv.slice(2)) {
    const bytes = new Uint8Array(await readFile(path));
    const report = await validator.validateBytes(bytes, { maxIssues: 100, writeTimestamp: false });
    const issues = report.issues;
    const messages = issues.messages.filter((m) => m.severity < 3).map((m) => `${m.code} ${m.pointer ?? ""}: ${m.message}`);
    console.log(JSON.stringify({ file: path, errors: issues.numErrors, warnings: issues.numWarnings, infos: issues.numInfos, hints: issues.numHints, messages }));
}
