// The Khronos glTF validator on each .glb named on the command line; prints one JSON report per file.
import { readFile } from "node:fs/promises";
import * as validator from "gltf-validator";

const reports = [];
for (const path of process.argv.slice(2)) {
  const report = await validator.validateBytes(new Uint8Array(await readFile(path)), { maxIssues: 100 });
  reports.push({ path, ...report.issues });
}
console.log(JSON.stringify(reports));
