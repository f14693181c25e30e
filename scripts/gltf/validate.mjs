// Khronos' glTF validator (npm gltf-validator) on each .glb given: prints its report's counts
// and every message, writes <file>.report.json beside it, exits 1 when any has errors.
import fs from "node:fs";
import validator from "gltf-validator";

let failed = false;
for (const file of process.argv.slice(2)) {
    const report = await validator.validateBytes(new Uint8Array(fs.readFileSync(file)), { maxIssues: 200 });
    fs.writeFileSync(file + ".report.json", JSON.stringify(report, null, 1));
    const i = report.issues;
    console.log(`${file}: ${i.numErrors} errors, ${i.numWarnings} warnings, ${i.numInfos} infos, ${i.numHints} hints ` +
        `(validator ${report.validatorVersion}; ${report.info.animationCount} animation(s), ` +
        `${report.info.totalVertexCount} vertices, morph targets: ${report.info.hasMorphTargets})`);
    for (const m of i.messages) console.log(`  ${["error", "warning", "info", "hint"][m.severity]} ${m.code} ${m.pointer ?? ""}: ${m.message}`);
    failed ||= i.numErrors > 0;
}
process.exit(failed ? 1 : 0);
