#!/usr/bin/env node
// Validate a glTF 2.0 asset (.glb or .gltf) with the Khronos glTF validator and print its JSON report.
// Usage: node validate.js FILE [--max-issues N]
// Exit code: 0 when the report has no errors, 1 when it has errors, 2 on bad usage or an unreadable file.
"use strict";
const fs = require("fs");
const path = require("path");
const validator = require("gltf-validator");

const args = process.argv.slice(2);
if (args.length < 1) {
  console.error("usage: node validate.js FILE.glb|FILE.gltf [--max-issues N]");
  process.exit(2);
}
const file = args[0];
const maxIssues = args.includes("--max-issues") ? Number(args[args.indexOf("--max-issues") + 1]) : 100;
let data;
try {
  data = new Uint8Array(fs.readFileSync(file));
} catch (err) {
  console.error(`cannot read ${file}: ${err.message}`);
  process.exit(2);
}
validator
  .validateBytes(data, {
    uri: path.basename(file),
    maxIssues,
    // External resources are not expected (a .glb is self-contained): refuse to load any.
    externalResourceFunction: (uri) => Promise.reject(new Error(`external resource ${uri} not allowed`)),
  })
  .then((report) => {
    process.stdout.write(JSON.stringify(report, null, 1) + "\n");
    process.exit(report.issues.numErrors > 0 ? 1 : 0);
  })
  .catch((err) => {
    console.error(`validator failed: ${err}`);
    process.exit(2);
  });
