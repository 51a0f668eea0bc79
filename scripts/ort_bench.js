#!/usr/bin/env node
// Times ONNX Runtime (CPU, all graph optimisations) on a jfd3 ONNX export, for jfd3_bench.
//
//   node scripts/ort_bench.js MODEL.onnx H W THREADS RUNS WARMUP [INPUT.f32]
//
// The input is [1,3,H,W] float32: read from INPUT.f32 (raw little-endian) when given, else a fixed
// pattern. Prints one JSON line: {"median_ms", "min_ms", "runs", "threads", "scores": [top 5]}.
// onnxruntime-node is found in build/ort/node_modules (scripts/install_ort.sh puts it there).
'use strict';
const fs = require('fs');
const path = require('path');

const ortDir = process.env.JFD3_ORT_DIR ||
    path.join(__dirname, '..', 'build', 'ort', 'node_modules', 'onnxruntime-node');
const ort = require(ortDir);

async function main() {
  const [model, h, w, threads, runs, warmup, inputFile] = process.argv.slice(2);
  const H = parseInt(h), W = parseInt(w), T = parseInt(threads);
  const session = await ort.InferenceSession.create(model, {
    executionProviders: ['cpu'],
    graphOptimizationLevel: 'all',
    intraOpNumThreads: T,
    interOpNumThreads: 1,
    executionMode: 'sequential',
  });
  let data;
  if (inputFile) {
    const buf = fs.readFileSync(inputFile);
    data = new Float32Array(buf.buffer, buf.byteOffset, buf.length / 4);
  } else {
    data = new Float32Array(3 * H * W);
    for (let i = 0; i < data.length; ++i) data[i] = ((i * 2654435761) % 1000) / 1000;
  }
  const feeds = {images: new ort.Tensor('float32', data, [1, 3, H, W])};
  let out;
  for (let i = 0; i < parseInt(warmup); ++i) out = await session.run(feeds);
  const times = [];
  for (let i = 0; i < parseInt(runs); ++i) {
    const t0 = process.hrtime.bigint();
    out = await session.run(feeds);
    times.push(Number(process.hrtime.bigint() - t0) / 1e6);
  }
  times.sort((a, b) => a - b);
  const mid = times.length >> 1;
  const median = times.length % 2 ? times[mid] : 0.5 * (times[mid - 1] + times[mid]);
  console.log(JSON.stringify({
    median_ms: median, min_ms: times[0], runs: times.length, threads: T,
    scores: Array.from(out.scores.data.slice(0, 5)),
    boxes: Array.from(out.boxes.data.slice(0, 20)),
  }));
}

main().catch((e) => {
  console.error('ort_bench: ' + e.message);
  process.exit(1);
});
