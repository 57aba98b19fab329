// The console UI builds into ../static, which the server embeds. `npm run dev` serves it with hot
// reload and proxies the API and WebSocket to a running `stageact serve` (STAGEACT_URL, default
// http://127.0.0.1:8080; open the dev page with ?token=… as printed by the server).
import { defineConfig } from "vitest/config";

const target = process.env.STAGEACT_URL ?? "http://127.0.0.1:8080";

export default defineConfig({
  base: "/",
  build: {
    outDir: "../static",
    emptyOutDir: true,
    assetsDir: "assets",
    sourcemap: false,
    target: "es2022",
  },
  // Vitest runs the unit tests only; e2e/ is the browser test, run by node --test.
  test: { include: ["src/**/*.test.ts"] },
  server: {
    proxy: {
      "/api": { target, changeOrigin: false },
      "/ws": { target, ws: true, changeOrigin: false },
    },
  },
});
