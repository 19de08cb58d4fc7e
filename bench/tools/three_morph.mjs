// Play a morph GLB in three.js inside headless Chromium and write what three.js computed.
// Serves three_morph.html, three (bench/tools/node_modules/three) and the GLB from a static
// server on 127.0.0.1, starts Chromium on it, and waits for the page's POST /result.
// Usage: node three_morph.mjs MODEL.glb T OUT_DIR
// Writes OUT_DIR/three_result.json (influences, positions, ...) and OUT_DIR/three_morph.png.
import http from "node:http";
import { spawn } from "node:child_process";
import { readFile, writeFile, rename, mkdtemp, rm } from "node:fs/promises";
import { tmpdir } from "node:os";
import path from "node:path";
import { fileURLToPath } from "node:url";

const here = path.dirname(fileURLToPath(import.meta.url));
const [model, t, outDir] = process.argv.slice(2);
if (!model || !t || !outDir) {
    console.error("usage: node three_morph.mjs MODEL.glb T OUT_DIR");
    process.exit(2);
}
const threeRoot = path.join(here, "node_modules", "three");
const types = { ".html": "text/html", ".js": "text/javascript", ".glb": "model/gltf-binary" };

async function writeAtomic(file, data) {
    await writeFile(file + ".tmp", data);
    await rename(file + ".tmp", file);
}

let chromium = null;
let profile = null;
let finishing = false;
async function finish(code, message) {
    if (finishing) return;
    finishing = true;
    if (message) console.error(message);
    if (chromium) {
        // Chromium runs as a process group (browser, renderer, GPU helper): kill all of it and
        // wait for the browser to go, so nothing writes into the profile while it is removed.
        const exited = new Promise((resolve) => { chromium.once("exit", resolve); setTimeout(resolve, 5000); });
        try { process.kill(-chromium.pid, "SIGKILL"); } catch { chromium.kill("SIGKILL"); }
        if (chromium.exitCode === null && chromium.signalCode === null) await exited;
    }
    // Best effort: a leftover temporary profile must not turn a result into a failure.
    if (profile) await rm(profile, { recursive: true, force: true, maxRetries: 10, retryDelay: 100 }).catch(() => {});
    process.exit(code);
}

const server = http.createServer(async (req, res) => {
    try {
        const url = new URL(req.url, "http://127.0.0.1");
        if (req.method === "POST" && url.pathname === "/result") {
            const chunks = [];
            for await (const c of req) chunks.push(c);
            res.end("ok");
            const result = JSON.parse(Buffer.concat(chunks).toString("utf8"));
            if (result.error) return finish(1, `three.js page failed: ${result.error}`);
            const png = result.png.replace(/^data:image\/png;base64,/, "");
            delete result.png;
            await writeAtomic(path.join(outDir, "three_morph.png"), Buffer.from(png, "base64"));
            await writeAtomic(path.join(outDir, "three_result.json"), JSON.stringify(result));
            return finish(0);
        }
        let file;
        if (url.pathname === "/") file = path.join(here, "three_morph.html");
        else if (url.pathname === "/model.glb") file = model;
        else if (url.pathname.startsWith("/three/")) {
            file = path.join(threeRoot, path.normalize(url.pathname.slice("/three/".length)));
            if (!file.startsWith(threeRoot)) throw new Error("outside three");
        } else throw new Error("not found");
        const body = await readFile(file);
        res.writeHead(200, { "content-type": types[path.extname(file)] ?? "application/octet-stream" });
        res.end(body);
    } catch (e) {
        res.writeHead(404);
        res.end(String(e));
    }
});

server.listen(0, "127.0.0.1", async () => {
    const port = server.address().port;
    profile = await mkdtemp(path.join(tmpdir(), "srif-chromium-"));
    const browser = process.env.CHROMIUM ?? "chromium";
    // WebGL without a GPU: ANGLE on SwiftShader (software), which Chromium only allows when asked.
    const args = ["--headless=new", "--no-sandbox", "--disable-dev-shm-usage", "--no-first-run", "--mute-audio",
        "--use-angle=swiftshader", "--enable-unsafe-swiftshader", `--user-data-dir=${profile}`,
        `http://127.0.0.1:${port}/?t=${encodeURIComponent(t)}`];
    chromium = spawn(browser, args, { stdio: ["ignore", "ignore", "pipe"], detached: true });
    let stderr = "";
    chromium.stderr.on("data", (d) => { stderr = (stderr + d).slice(-4000); });
    chromium.on("error", (e) => finish(1, `could not start ${browser}: ${e.message}`));
    chromium.on("exit", (code) => { if (!finishing && code !== null && code !== 0) finish(1, `${browser} exited with ${code}: ${stderr}`); });
    setTimeout(() => finish(1, `no result from the page in 120 s; chromium said: ${stderr}`), 120000);
});
