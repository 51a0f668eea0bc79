// jfd3_bench: per-stage and end-to-end latency of the engine, side by side with PyTorch CPU and
// ONNX Runtime CPU on the same weights and input, in one run (this machine is noisy: compare
// ratios measured together, never numbers from different runs).
//
//   jfd3_bench [--model FILE] [--size HxW]... [--threads N]... [--precision fp32|bf16]...
//              [--runs N] [--warmup N] [--json OUT] [--no-peers] [--work-dir DIR] [--busy N]
//
// Each precision gets its own rows; the peers (float32) are timed once per size and thread
// count, and every precision's ratios are taken against those same timings. With --threads 1
// and 2 among the counts, the 1→2 speed-up is also measured with the two detectors taking turns
// frame by frame (interleaved_scaling), which this machine's slow spells disturb less.
//
// After the table it measures this CPU's float32 FMA peak for each thread count (fma_peak.h) and,
// with the peers' FLOP count, prints each configuration's sustained GFLOPS as a share of it.
//
// --busy N runs N threads that spin on nothing while everything is timed: the load of other
// processes on the same cores, under which a detector must still use the cores it gets.
//
// --work-dir keeps the peers' input tensors and the ONNX exports in DIR and reuses an export found
// there (exporting takes longer than timing; a later run in a quiet window then only times).
//
// Peak RSS is measured per configuration in a child process (this binary with --rss-only) that
// loads the model and runs a few frames of that one size: getrusage's peak of this process
// would mix every size and thread count it ran.
#include <malloc.h>
#include <sys/resource.h>
#include <unistd.h>

#include <algorithm>
#include <array>
#include <atomic>
#include <chrono>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <iostream>
#include <map>
#include <memory>
#include <optional>
#include <string>
#include <thread>
#include <tuple>
#include <vector>

#include <nlohmann/json.hpp>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>

#include "fma_peak.h"
#include "jfd3/data/cli.h"
#include "jfd3/data/json_io.h"
#include "jfd3/detector.h"
#include "jfd3/error.h"

namespace fs = std::filesystem;
using jfd3::data::ArgCursor;
using jfd3::data::UsageError;

namespace {

const char* kUsage =
    "usage: jfd3_bench [--model FILE] [--size HxW]... [--threads N]... [--precision fp32|bf16]...\n"
    "                  [--runs N] [--warmup N] [--json OUT] [--no-peers] [--rss-only]\n"
    "                  [--work-dir DIR] [--busy N]\n"
    "defaults: sizes 512x640 and 640x640, threads 1 and 2, fp32, 30 runs after 3 warm-up runs.\n"
    "Peers (PyTorch via /usr/bin/python3, ONNX Runtime via node + scripts/install_ort.sh) run on\n"
    "the same weights and the same input tensor. --rss-only (one --size, one --threads) runs\n"
    "the detector alone and prints its peak RSS as JSON (what the table's RSS column runs).\n"
    "--busy N keeps N spinning threads beside the detector and the peers while they are timed\n"
    "(another process taking cores, as other nodes do on a robot's computer).\n";

struct Stats {
  double min = 0, median = 0;
};

// --busy: threads that spin until destroyed, each as demanding of a core as a busy process.
class BusyThreads {
 public:
  explicit BusyThreads(int n) {
    for (int i = 0; i < n; ++i) {
      threads_.emplace_back([this] {
        while (!stop_.load(std::memory_order_relaxed)) {
        }
      });
    }
  }
  ~BusyThreads() {
    stop_ = true;
    for (auto& t : threads_) t.join();
  }

 private:
  std::atomic<bool> stop_{false};
  std::vector<std::thread> threads_;
};

Stats stats(std::vector<double> v) {
  Stats s;
  if (v.empty()) return s;
  std::sort(v.begin(), v.end());
  s.min = v.front();
  s.median = v.size() % 2 ? v[v.size() / 2] : 0.5 * (v[v.size() / 2 - 1] + v[v.size() / 2]);
  return s;
}

double peak_rss_mb() {
  rusage u{};
  getrusage(RUSAGE_SELF, &u);
  return u.ru_maxrss / 1024.0;  // kB on Linux
}

// Runs a shell command and returns its stdout's last line parsed as JSON (null on failure).
nlohmann::json run_json(const std::string& cmd) {
  std::unique_ptr<FILE, int (*)(FILE*)> pipe(popen(cmd.c_str(), "r"), pclose);
  if (!pipe) return nullptr;
  std::string out, line;
  std::array<char, 4096> buf{};
  while (fgets(buf.data(), buf.size(), pipe.get())) out += buf.data();
  const auto nl = out.find_last_of('\n', out.size() >= 2 ? out.size() - 2 : 0);
  line = nl == std::string::npos ? out : out.substr(nl + 1);
  try {
    return nlohmann::json::parse(line);
  } catch (const nlohmann::json::exception&) {
    std::cerr << "jfd3_bench: peer command failed: " << cmd << "\n" << out << "\n";
    return nullptr;
  }
}

std::string shell_quote(const std::string& s) {
  std::string q = "'";
  for (char c : s) q += c == '\'' ? std::string("'\\''") : std::string(1, c);
  return q + "'";
}

struct Config {
  int h, w, threads;
};

cv::Mat bench_frame(const cv::Mat& sample, int h, int w) {
  cv::Mat frame;
  cv::resize(sample, frame, cv::Size(w, h), 0, 0, cv::INTER_LINEAR);
  return frame;
}

// Wall time of one Detector::detect, ms.
double detect_ms(jfd3::Detector& det, const cv::Mat& frame, jfd3::DetectionResult& r) {
  const auto t0 = std::chrono::steady_clock::now();
  det.detect(frame, r);
  return std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - t0).count();
}

// The --rss-only child: the detector process at one size, nothing else.
int rss_only(const std::string& model, const cv::Mat& sample, int h, int w, int threads,
             jfd3::Precision precision, int runs) {
  jfd3::DetectorOptions opt;
  opt.model_path = model;
  opt.threads = threads;
  opt.precision = precision;
  jfd3::Detector det(opt);
  const cv::Mat frame = bench_frame(sample, h, w);
  jfd3::DetectionResult r;
  for (int i = 0; i < runs; ++i) det.detect(frame, r);
  // The heap in use (the engine's buffers and weights; mapped libraries are the rest of the RSS).
  const struct mallinfo2 mi = mallinfo2();
  std::printf("{\"peak_rss_mb\": %.2f, \"heap_mb\": %.2f}\n", peak_rss_mb(),
              static_cast<double>(mi.uordblks + mi.hblkhd) / (1 << 20));
  return 0;
}

// The two scaling targets from the configurations measured: 1→2 thread speed-up per size, and
// ms per megapixel per size and thread count (flat = linear in pixels).
void print_scaling(nlohmann::json& report) {
  const nlohmann::json& cfgs = report["configs"];
  for (const auto& a : cfgs) {
    if (a["threads"] != 1) continue;
    for (const auto& b : cfgs) {
      if (b["threads"] != 2 || b["size"] != a["size"] || b["precision"] != a["precision"]) continue;
      const double s = a["jfd3_median_ms"].get<double>() / b["jfd3_median_ms"].get<double>();
      const std::string prec = a["precision"];
      std::printf("threads 1->2 at %dx%d, %s: %.2fx\n", a["size"][0].get<int>(),
                  a["size"][1].get<int>(), prec.c_str(), s);
      report["speedup_1_to_2"][prec][std::to_string(a["size"][0].get<int>()) + "x" +
                                     std::to_string(a["size"][1].get<int>())] = s;
    }
  }
  for (const auto& c : cfgs) {
    const double mp = c["size"][0].get<double>() * c["size"][1].get<double>() / 1e6;
    const std::string prec = c["precision"];
    std::printf("%dx%d, %d thr, %s: %.1f ms per megapixel\n", c["size"][0].get<int>(),
                c["size"][1].get<int>(), c["threads"].get<int>(), prec.c_str(),
                c["jfd3_median_ms"].get<double>() / mp);
  }
}

// The float32 FMA peak measured now for each thread count, and each configuration's sustained
// rate against it (the model's FLOPs come from the PyTorch peer's count, so only with peers): how
// close a frame is to what this CPU can do at all, and what the 40 ms target of the headline
// configuration asks of it.
void print_peak(const std::vector<int>& thread_counts, nlohmann::json& report) {
  for (const int t : thread_counts) {
    const double peak = jfd3_tools::fma_peak_gflops(t);
    report["fma_peak_gflops"][std::to_string(t)] = peak;
    std::printf("fp32 FMA peak, %d thr: %.1f GFLOPS (12 register chains, best of 5)\n", t, peak);
  }
  if (!report.contains("gflops")) return;
  for (auto& c : report["configs"]) {
    const std::string size =
        std::to_string(c["size"][0].get<int>()) + "x" + std::to_string(c["size"][1].get<int>());
    if (!report["gflops"].contains(size)) continue;
    const double gflop = report["gflops"][size].get<double>();
    const double peak = report["fma_peak_gflops"][std::to_string(c["threads"].get<int>())];
    const double rate = gflop / (c["jfd3_median_ms"].get<double>() * 1e-3);
    c["sustained_gflops"] = rate;
    std::printf("%s, %d thr, %s: %.2f GFLOP in %.2f ms = %.1f GFLOPS, %.0f%% of the fp32 peak\n",
                size.c_str(), c["threads"].get<int>(), c["precision"].get<std::string>().c_str(),
                gflop, c["jfd3_median_ms"].get<double>(), rate, 100 * rate / peak);
    if (size == "512x640" && c["threads"] == 2) {
      std::printf("  40 ms at %s on 2 threads needs %.1f GFLOPS: %.0f%% of the fp32 peak\n",
                  size.c_str(), gflop / 0.040, 100 * gflop / 0.040 / peak);
    }
  }
}

// The 1→2 thread speed-up measured frame by frame: a 1-thread and a 2-thread detector take turns
// on the same input (which one goes first alternates), and each pair's ratio is taken. This
// machine's slow spells last seconds, longer than a frame: they fall on both frames of a pair,
// where the table's two rows, timed one after the other, may see one spell and not the other.
void interleaved_scaling(const std::string& model, const cv::Mat& sample,
                         const std::vector<std::pair<int, int>>& sizes,
                         const std::vector<jfd3::Precision>& precisions, int runs, int warmup,
                         nlohmann::json& report) {
  for (const jfd3::Precision precision : precisions) {
    jfd3::DetectorOptions opt;
    opt.model_path = model;
    opt.precision = precision;
    opt.threads = 1;
    jfd3::Detector one(opt);
    opt.threads = 2;
    jfd3::Detector two(opt);
    const std::string prec = jfd3::precision_name(precision);
    for (const auto& [h, w] : sizes) {
      const cv::Mat frame = bench_frame(sample, h, w);
      jfd3::DetectionResult r;
      std::vector<double> ms1, ms2, ratio;
      for (int i = 0; i < warmup + runs; ++i) {
        double a, b;
        if (i % 2 == 0) {
          a = detect_ms(one, frame, r);
          b = detect_ms(two, frame, r);
        } else {
          b = detect_ms(two, frame, r);
          a = detect_ms(one, frame, r);
        }
        if (i < warmup) continue;
        ms1.push_back(a);
        ms2.push_back(b);
        ratio.push_back(a / b);
      }
      const double med_ratio = stats(ratio).median, med1 = stats(ms1).median,
                   med2 = stats(ms2).median;
      std::printf(
          "threads 1->2 at %dx%d, %s, interleaved (%d frame pairs): %.2fx median pair ratio "
          "(medians %.2f / %.2f ms)\n",
          h, w, prec.c_str(), runs, med_ratio, med1, med2);
      report["speedup_1_to_2_interleaved"][prec][std::to_string(h) + "x" + std::to_string(w)] = {
          {"median_pair_ratio", med_ratio},
          {"median_ms_1", med1},
          {"median_ms_2", med2},
          {"pairs", runs}};
    }
  }
}

}  // namespace

int main(int argc, char** argv) {
  std::string model = JFD3_DEFAULT_MODEL, json_out, work_dir;
  std::vector<std::pair<int, int>> sizes;
  std::vector<int> thread_counts;
  std::vector<jfd3::Precision> precisions;
  int runs = 30, warmup = 3;
  bool peers = true, rss_child = false;
  int busy_threads = 0;
  try {
    ArgCursor args(argc, argv);
    while (!args.done()) {
      const std::string a = args.take();
      if (a == "--model")
        model = args.value(a);
      else if (a == "--json")
        json_out = args.value(a);
      else if (a == "--runs")
        runs = static_cast<int>(args.integer(a));
      else if (a == "--warmup")
        warmup = static_cast<int>(args.integer(a));
      else if (a == "--threads")
        thread_counts.push_back(static_cast<int>(args.integer(a)));
      else if (a == "--busy")
        busy_threads = static_cast<int>(args.integer(a));
      else if (a == "--no-peers")
        peers = false;
      else if (a == "--rss-only")
        rss_child = true;
      else if (a == "--work-dir")
        work_dir = args.value(a);
      else if (a == "--precision") {
        jfd3::Precision p;
        const std::string v = args.value(a);
        if (!jfd3::parse_precision(v, &p))
          throw UsageError{"--precision: fp32 or bf16, got '" + v + "'"};
        precisions.push_back(p);
      } else if (a == "--size") {
        const std::string v = args.value(a);
        int h = 0, w = 0;
        if (std::sscanf(v.c_str(), "%dx%d", &h, &w) != 2 || h <= 0 || w <= 0 || h % 32 || w % 32) {
          throw UsageError{"--size: expected HxW, multiples of 32, got '" + v + "'"};
        }
        sizes.emplace_back(h, w);
      } else if (a == "-h" || a == "--help") {
        std::cout << kUsage;
        return 0;
      } else {
        throw UsageError{"unknown argument '" + a + "'"};
      }
    }
    if (runs < 1 || warmup < 0) throw UsageError{"--runs >= 1, --warmup >= 0"};
    if (busy_threads < 0 || busy_threads > 64) throw UsageError{"--busy: 0 to 64 threads"};
    if (rss_child && (sizes.size() != 1 || thread_counts.size() != 1 || precisions.size() > 1)) {
      throw UsageError{
          "--rss-only takes exactly one --size and one --threads, at most one --precision"};
    }
    if (precisions.empty()) precisions = {jfd3::Precision::kFloat32};
  } catch (const UsageError& e) {
    std::cerr << "jfd3_bench: " << e.message << "\n" << kUsage;
    return 2;
  }
  const std::string src = JFD3_SOURCE_DIR;
  const cv::Mat sample =
      cv::imread(src + "/test/fixtures/IR_DRONE_025_f100.png", cv::IMREAD_GRAYSCALE);
  if (sample.empty()) {
    std::cerr << "jfd3_bench: " << src << "/test/fixtures/IR_DRONE_025_f100.png missing\n";
    return 1;
  }
  if (rss_child) {
    try {
      return rss_only(model, sample, sizes[0].first, sizes[0].second, thread_counts[0],
                      precisions[0], std::max(runs, 1));
    } catch (const jfd3::Error& e) {
      std::cerr << "jfd3_bench: " << e.what() << "\n";
      return 1;
    }
  }
  if (sizes.empty()) sizes = {{512, 640}, {640, 640}};
  if (thread_counts.empty()) thread_counts = {1, 2};
  const fs::path tmp = work_dir.empty()
                           ? fs::temp_directory_path() / ("jfd3_bench_" + std::to_string(getpid()))
                           : fs::absolute(work_dir);  // the peers run in another directory
  fs::create_directories(tmp);

  nlohmann::json report = {{"model", model},
                           {"runs", runs},
                           {"warmup", warmup},
                           {"busy_threads", busy_threads},
                           {"configs", {}}};
  std::optional<BusyThreads> busy;
  if (busy_threads > 0) {
    busy.emplace(busy_threads);
    std::printf("jfd3_bench: %d busy thread(s) spinning beside everything timed\n", busy_threads);
  }
  std::printf("jfd3_bench: %s, %d runs after %d warm-up, load %s\n", model.c_str(), runs, warmup,
              [] {
                std::ifstream f("/proc/loadavg");
                std::string s;
                std::getline(f, s);
                return s;
              }()
                  .c_str());
  std::printf("%-9s %3s %4s | %7s %7s %7s %7s %7s %7s %7s | %8s %8s | %8s %8s | %6s %6s | %6s\n",
              "size", "thr", "prec", "pre", "fdd", "stem+g", "backbn", "enc", "dec", "post",
              "jfd3 med", "min", "ort med", "torch", "/ort", "/torch", "RSS MB");
  // The peers' timings per (threads, size), measured with the first precision and reused.
  std::map<std::string, std::pair<double, double>> peer_ms;  // ort, torch
  try {
    for (int threads : thread_counts) {
      for (const jfd3::Precision precision : precisions) {
        jfd3::DetectorOptions opt;
        opt.model_path = model;
        opt.threads = threads;
        opt.precision = precision;
        jfd3::Detector det(opt);
        const std::string prec = jfd3::precision_name(precision);
        for (const auto& [h, w] : sizes) {
          const std::string config_key =
              std::to_string(threads) + "/" + std::to_string(h) + "x" + std::to_string(w);
          const cv::Mat frame = bench_frame(sample, h, w);
          jfd3::DetectionResult r;
          std::vector<double> total, st[7];
          for (int i = 0; i < warmup + runs; ++i) {
            const double ms = detect_ms(det, frame, r);
            if (i < warmup) continue;
            total.push_back(ms);
            const jfd3::StageTimes& t = r.times;
            const double v[7] = {t.preprocess, t.fdd,     t.stem_fsgm,  t.backbone,
                                 t.encoder,    t.decoder, t.postprocess};
            for (int k = 0; k < 7; ++k) st[k].push_back(v[k]);
          }
          const Stats e2e = stats(total);
          nlohmann::json cfg = {{"size", {h, w}},
                                {"threads", threads},
                                {"precision", prec},
                                {"jfd3_median_ms", e2e.median},
                                {"jfd3_min_ms", e2e.min}};
          const char* names[7] = {"preprocess", "fdd",     "stem_fsgm",  "backbone",
                                  "encoder",    "decoder", "postprocess"};
          double med[7];
          for (int k = 0; k < 7; ++k) {
            med[k] = stats(st[k]).median;
            cfg["stages_median_ms"][names[k]] = med[k];
          }
          cfg["fps"] = 1000.0 / e2e.median;
          cfg["top_scores"] = nlohmann::json::array();
          for (std::size_t k = 0; k < std::min<std::size_t>(5, r.detections.size()); ++k) {
            cfg["top_scores"].push_back(r.detections[k].score);
          }
          double ort = 0, torch = 0;
          if (peers && peer_ms.count(config_key)) {
            std::tie(ort, torch) = peer_ms[config_key];
          } else if (peers) {
            // The exact model input the engine saw, for both peers.
            jfd3::Preprocessor pre;
            jfd3::Tensor x;
            pre.run(frame, x);
            const fs::path in =
                tmp / ("in_" + std::to_string(h) + "x" + std::to_string(w) + ".f32");
            std::ofstream(in, std::ios::binary)
                .write(reinterpret_cast<const char*>(x.data()), x.numel() * sizeof(float));
            const fs::path onnx =
                tmp / ("model_" + std::to_string(h) + "x" + std::to_string(w) + ".onnx");
            const std::string size = std::to_string(h) + "x" + std::to_string(w);
            const nlohmann::json t = run_json(
                // Debian's torch calls OpenBLAS (pthreads) for Linear/matmul, which would otherwise
                // use every core whatever torch.set_num_threads says.
                "cd " + shell_quote(src + "/training") + " && OPENBLAS_NUM_THREADS=" +
                std::to_string(threads) + " OMP_NUM_THREADS=" + std::to_string(threads) +
                " /usr/bin/python3 -m jfd3.bench_torch --model " +
                shell_quote(fs::absolute(model).string()) + " --size " + size + " --threads " +
                std::to_string(threads) + " --runs " + std::to_string(runs) + " --warmup " +
                std::to_string(warmup) + " --input " + shell_quote(in.string()) +
                (fs::exists(onnx) ? "" : " --onnx " + shell_quote(onnx.string())) + " 2>/dev/null");
            if (!t.is_null()) {
              torch = t["median_ms"].get<double>();
              cfg["torch_median_ms"] = torch;
              cfg["torch_min_ms"] = t["min_ms"];
              cfg["torch_top_scores"] = t["scores"];
              report["params"] = t["params"];
              report["gflops"][size] = 2.0 * t["gmacs"].get<double>();
            }
            if (fs::exists(onnx)) {
              const nlohmann::json o = run_json(
                  "node " + shell_quote(src + "/scripts/ort_bench.js") + " " +
                  shell_quote(onnx.string()) + " " + std::to_string(h) + " " + std::to_string(w) +
                  " " + std::to_string(threads) + " " + std::to_string(runs) + " " +
                  std::to_string(warmup) + " " + shell_quote(in.string()));
              if (!o.is_null()) {
                ort = o["median_ms"].get<double>();
                cfg["ort_median_ms"] = ort;
                cfg["ort_min_ms"] = o["min_ms"];
                cfg["ort_top_scores"] = o["scores"];
              }
            }
            peer_ms[config_key] = {ort, torch};
          }
          if (ort > 0) cfg["ratio_vs_ort"] = e2e.median / ort;
          if (torch > 0) cfg["ratio_vs_torch"] = e2e.median / torch;
          // Peak RSS of a detector-only process at this size (see the file comment).
          double rss = 0;
          {
            const nlohmann::json m = run_json(
                shell_quote(fs::read_symlink("/proc/self/exe").string()) + " --rss-only --model " +
                shell_quote(model) + " --size " + std::to_string(h) + "x" + std::to_string(w) +
                " --threads " + std::to_string(threads) + " --precision " + prec + " --runs 3");
            if (!m.is_null()) {
              rss = m["peak_rss_mb"].get<double>();
              cfg["peak_rss_mb"] = rss;
            }
          }
          std::printf(
              "%4dx%-4d %3d %4s | %7.2f %7.2f %7.2f %7.2f %7.2f %7.2f %7.2f | %8.2f %8.2f | %8.2f "
              "%8.2f | %6.2f %6.2f | %6.1f\n",
              h, w, threads, prec.c_str(), med[0], med[1], med[2], med[3], med[4], med[5], med[6],
              e2e.median, e2e.min, ort, torch, ort > 0 ? e2e.median / ort : 0.0,
              torch > 0 ? e2e.median / torch : 0.0, rss);
          std::fflush(stdout);
          report["configs"].push_back(cfg);
          // The headline configuration of the issues (float32, as the targets are stated).
          if (h == 512 && w == 640 && threads == 2 && precision == jfd3::Precision::kFloat32) {
            report["jfd3_median_ms"] = e2e.median;
            report["peak_rss_mb"] = rss;
            if (ort > 0) report["ort_median_ms"] = ort;
            if (torch > 0) report["torch_median_ms"] = torch;
            report["stages_median_ms"] = cfg["stages_median_ms"];
          }
        }
      }
    }
  } catch (const jfd3::Error& e) {
    std::cerr << "jfd3_bench: " << e.what() << "\n";
    if (work_dir.empty()) fs::remove_all(tmp);
    return 1;
  }
  if (work_dir.empty()) fs::remove_all(tmp);
  print_scaling(report);
  const auto has = [&](int t) {
    return std::find(thread_counts.begin(), thread_counts.end(), t) != thread_counts.end();
  };
  if (has(1) && has(2)) {
    try {
      interleaved_scaling(model, sample, sizes, precisions, runs, warmup, report);
    } catch (const jfd3::Error& e) {
      std::cerr << "jfd3_bench: " << e.what() << "\n";
      return 1;
    }
  }
  busy.reset();  // the peak is the CPU's, measured alone
  print_peak(thread_counts, report);
  if (report.contains("params")) {
    std::printf("params %.3f M (inference path)", report["params"].get<double>() / 1e6);
    for (auto& [size, g] : report["gflops"].items())
      std::printf(", %s %.2f GFLOPs", size.c_str(), g.get<double>());
    std::printf("\n");
  }
  if (!json_out.empty()) jfd3::data::write_json_atomic(json_out, report, 1);
  return 0;
}
