// Bundles the console (src/main.js with three.js and its OrbitControls / CSS2DRenderer add-ons) into one
// minified ES module, static/build/console.js, served by the API at /console/assets/build/console.js.
// Run by `./ssg.sh setup` after `npm ci`; `node build.mjs --watch` rebuilds on every change while developing.
import * as esbuild from "esbuild";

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

if (process.argv.includes("--watch")) {
  const ctx = await esbuild.context(options);
  await ctx.watch();
} else {
  const result = await esbuild.build({ ...options, metafile: true });
  const out = result.metafile.outputs["static/build/console.js"];
  console.log(`static/build/console.js: ${(out.bytes / 1024).toFixed(0)} KiB`);
}
