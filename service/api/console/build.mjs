// Bundles the console (src/main.js with three.js and its OrbitControls / CSS2DRenderer add-ons) into one
// minified ES module, static/build/console.js, served by the API at /console/assets/build/console.js, and copies
// the API documentation pages' assets (Swagger UI from swagger-ui-dist, ReDoc's standalone bundle) into
// static/build/docs/, served at /docs/assets (service/api/docs.py), so /docs and /redoc work offline.
// Run by `./ssg.sh setup` after `npm ci`; `node build.mjs --watch` rebuilds on every change while developing.
import { copyFileSync, mkdirSync, readFileSync, writeFileSync } from "node:fs";
import * as esbuild from "esbuild";

const DOCS_ASSETS = [
  ["node_modules/swagger-ui-dist/swagger-ui-bundle.js", "swagger-ui-bundle.js"],
  ["node_modules/swagger-ui-dist/swagger-ui.css", "swagger-ui.css"],
  ["node_modules/swagger-ui-dist/favicon-32x32.png", "favicon-32x32.png"],
  ["node_modules/swagger-ui-dist/LICENSE", "LICENSE.swagger-ui.txt"],
  ["node_modules/redoc/LICENSE", "LICENSE.redoc.txt"],
];

// ReDoc's sidebar badge loads its logo from Redocly's CDN (no option turns it off): offline that is a failed
// request and a console error, so the copy points the image at an empty inline SVG (the badge's text stays).
const REDOC_LOGO = '"https://cdn.redoc.ly/redoc/logo-mini.svg"';
const EMPTY_SVG = '"data:image/svg+xml,%3Csvg xmlns=%27http://www.w3.org/2000/svg%27/%3E"';

function copyDocsAssets() {
  mkdirSync("static/build/docs", { recursive: true });
  for (const [from, to] of DOCS_ASSETS) copyFileSync(from, `static/build/docs/${to}`);
  const redoc = readFileSync("node_modules/redoc/bundles/redoc.standalone.js", "utf8");
  if (redoc.split(REDOC_LOGO).length !== 2) {
    throw new Error(`redoc.standalone.js: expected one ${REDOC_LOGO} to replace; check the redoc version`);
  }
  writeFileSync("static/build/docs/redoc.standalone.js", redoc.replace(REDOC_LOGO, EMPTY_SVG));
}

const options = {
  entryPoints: ["src/main.js"],
  bundle: true,
  format: "esm",
  target: "es2022",
  minify: true,
  sourcemap: true,
  legalComments: "linked",
  outfile: "static/build/console.js",
  logLevel: "warning",
};

copyDocsAssets();
if (process.argv.includes("--watch")) {
  const ctx = await esbuild.context(options);
  await ctx.watch();
} else {
  const result = await esbuild.build({ ...options, metafile: true });
  const out = result.metafile.outputs["static/build/console.js"];
  console.log(`static/build/console.js: ${(out.bytes / 1024).toFixed(0)} KiB, docs assets in static/build/docs/`);
}
