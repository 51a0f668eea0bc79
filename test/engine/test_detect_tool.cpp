// jfd3_detect end to end (the executable, on the reference weights): COCO mode maps image ids
// and category names to the ground truth's, plain mode reads images, folders and videos, and
// mistakes give a non-zero exit with the reason.
#include <gtest/gtest.h>

#include <array>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <map>
#include <set>
#include <sstream>
#include <string>

#include <unistd.h>

#include <nlohmann/json.hpp>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>

#include "jfd3/data/coco_eval.h"
#include "jfd3/weights.h"
#include "parity.h"

namespace fs = std::filesystem;
using nlohmann::json;

namespace {

const std::string kFrame = std::string(JFD3_SOURCE_DIR) + "/test/fixtures/IR_DRONE_025_f100.png";
const std::string kClip = std::string(JFD3_SOURCE_DIR) + "/test/fixtures/IR_DRONE_025.mp4";

struct ToolRun {
  int status;
  std::string output;  // stdout + stderr
};

ToolRun run(const std::string& args) {
  const std::string cmd = std::string(JFD3_DETECT_BIN) + " --threads 2 --model " +
                          jfd3::testing::golden_path("reference_model.safetensors") + " " + args +
                          " 2>&1";
  ToolRun r{0, ""};
  FILE* pipe = popen(cmd.c_str(), "r");
  char buf[4096];
  while (pipe && fgets(buf, sizeof buf, pipe)) r.output += buf;
  r.status = pipe ? WEXITSTATUS(pclose(pipe)) : -1;
  return r;
}

json read_json(const fs::path& p) {
  std::ifstream in(p);
  return json::parse(in);
}

class DetectTool : public ::testing::Test {
 protected:
  void SetUp() override {
    dir_ = fs::path(::testing::TempDir()) /
           ("jfd3_detect_" + std::to_string(::getpid()) + "_" +
            ::testing::UnitTest::GetInstance()->current_test_info()->name());
    fs::remove_all(dir_);
    fs::create_directories(dir_ / "images");
    const cv::Mat frame = cv::imread(kFrame, cv::IMREAD_UNCHANGED);
    ASSERT_FALSE(frame.empty());
    cv::Mat wide;
    cv::resize(frame, wide, cv::Size(300, 256));
    cv::imwrite((dir_ / "images" / "a.png").string(), frame);
    cv::imwrite((dir_ / "images" / "b.png").string(), wide);
  }
  void TearDown() override { fs::remove_all(dir_); }
  fs::path dir_;
};

TEST_F(DetectTool, CocoModeUsesTheGroundTruthsIdsAndCategories) {
  const json gt = {{"images",
                    {{{"id", 11}, {"file_name", "a.png"}, {"width", 320}, {"height", 256}},
                     {{"id", 42}, {"file_name", "b.png"}, {"width", 300}, {"height", 256}}}},
                   {"annotations", json::array()},
                   {"categories", {{{"id", 9}, {"name", "bird"}}, {{"id", 7}, {"name", "drone"}}}}};
  std::ofstream(dir_ / "gt.json") << gt.dump();
  const ToolRun r = run("--quiet --coco " + (dir_ / "gt.json").string() + " --image-root " +
                        (dir_ / "images").string() + " --out " + (dir_ / "dt.json").string());
  ASSERT_EQ(r.status, 0) << r.output;
  EXPECT_NE(r.output.find("summary: 2 frames"), std::string::npos) << r.output;
  const json dt = read_json(dir_ / "dt.json");
  ASSERT_TRUE(dt.is_array());
  ASSERT_EQ(dt.size(),
            200u);  // 100 per image (the default --max-detections), all kept (threshold 0)
  std::map<int64_t, int> per_image;
  for (const json& d : dt) {
    ++per_image[d["image_id"].get<int64_t>()];
    EXPECT_EQ(d["category_id"], 7);  // the model's one class, "drone"
    ASSERT_EQ(d["bbox"].size(), 4u);
    EXPECT_GE(d["bbox"][2].get<double>(), 0.0);
    EXPECT_GE(d["bbox"][3].get<double>(), 0.0);
    EXPECT_LE(d["bbox"][0].get<double>() + d["bbox"][2].get<double>(), 320.0 + 1e-3);
    EXPECT_GE(d["score"].get<double>(), 0.0);
    EXPECT_LE(d["score"].get<double>(), 1.0);
  }
  EXPECT_EQ(per_image, (std::map<int64_t, int>{{11, 100}, {42, 100}}));
}

TEST_F(DetectTool, ImagesFoldersAndVideos) {
  const ToolRun r = run("--threshold 0.2 --annotate " + (dir_ / "annotated").string() + " --out " +
                        (dir_ / "dt.json").string() + " --video-step 100 " +
                        (dir_ / "images").string() + " " + kFrame + " " + kClip);
  ASSERT_EQ(r.status, 0) << r.output;
  // 2 folder images + 1 image + frames 0, 100, 200, 300 of the 301-frame clip.
  EXPECT_NE(r.output.find("summary: 7 frames"), std::string::npos) << r.output;
  EXPECT_NE(r.output.find("IR_DRONE_025.mp4#300"), std::string::npos) << r.output;
  const json dt = read_json(dir_ / "dt.json");
  std::set<std::string> files;
  for (const json& d : dt) {
    files.insert(fs::path(d["file_name"].get<std::string>()).filename().string());
    EXPECT_GE(d["score"].get<double>(), 0.2);
  }
  EXPECT_TRUE(files.count("a.png") && files.count("b.png") && files.count("IR_DRONE_025.mp4"));
  EXPECT_TRUE(fs::exists(dir_ / "annotated" / "b.png"));
  EXPECT_TRUE(fs::exists(dir_ / "annotated" / "IR_DRONE_025_200.png"));
}

TEST_F(DetectTool, MistakesGiveAReasonAndAFailureStatus) {
  ToolRun r = run("--model /nonexistent/m.safetensors " + kFrame);
  EXPECT_EQ(r.status, 1);
  EXPECT_NE(r.output.find("/nonexistent/m.safetensors"), std::string::npos) << r.output;

  std::ofstream(dir_ / "images" / "broken.png") << "not a png";
  r = run("--out " + (dir_ / "dt.json").string() + " " + (dir_ / "images" / "broken.png").string() +
          " " + kFrame);
  EXPECT_EQ(r.status, 1) << r.output;
  EXPECT_NE(r.output.find("broken.png"), std::string::npos) << r.output;
  EXPECT_TRUE(fs::exists(dir_ / "dt.json"));  // the good frame's results are still written

  const json gt = {{"images", {{{"id", 1}, {"file_name", "a.png"}}}},
                   {"categories", {{{"id", 1}, {"name", "car"}}}}};
  std::ofstream(dir_ / "gt.json") << gt.dump();
  r = run("--coco " + (dir_ / "gt.json").string() + " --image-root " + (dir_ / "images").string());
  EXPECT_EQ(r.status, 1);
  EXPECT_NE(r.output.find("none of the model's classes"), std::string::npos) << r.output;

  r = run("--size 100x100 " + kFrame);
  EXPECT_EQ(r.status, 2) << r.output;

  r = run("--precision int8 " + kFrame);
  EXPECT_EQ(r.status, 2) << r.output;
  EXPECT_NE(r.output.find("--precision: fp32 or bf16"), std::string::npos) << r.output;

  r = run("--nms 1.5 " + kFrame);
  EXPECT_EQ(r.status, 2) << r.output;
  EXPECT_NE(r.output.find("--nms: an IoU in (0, 1)"), std::string::npos) << r.output;
}

// Pairs of same-class COCO results overlapping above `iou`.
int overlapping_pairs(const json& dets, double iou) {
  int n = 0;
  for (std::size_t i = 0; i < dets.size(); ++i) {
    for (std::size_t j = i + 1; j < dets.size(); ++j) {
      if (dets[i]["category_id"] != dets[j]["category_id"]) continue;
      const auto a = dets[i]["bbox"].get<std::array<double, 4>>();
      const auto b = dets[j]["bbox"].get<std::array<double, 4>>();
      n += jfd3::data::box_iou(a.data(), b.data(), false) > iou;
    }
  }
  return n;
}

// --nms: the reference weights' top 100 repeat some boxes; with it no two of a class overlap
// above the IoU, the best detection stays, and the top 100 is refilled from the other candidates.
TEST_F(DetectTool, NmsRemovesRepeatedBoxes) {
  const fs::path plain = dir_ / "plain.json", nms = dir_ / "nms.json";
  ASSERT_EQ(run("--quiet --out " + plain.string() + " " + kFrame).status, 0);
  const ToolRun r = run("--quiet --nms 0.5 --out " + nms.string() + " " + kFrame);
  ASSERT_EQ(r.status, 0) << r.output;
  const json a = read_json(plain), b = read_json(nms);
  ASSERT_EQ(a.size(), 100u);
  ASSERT_FALSE(b.empty());
  EXPECT_LE(b.size(), 100u);
  EXPECT_GT(overlapping_pairs(a, 0.5), 0);
  EXPECT_EQ(overlapping_pairs(b, 0.5), 0);
  EXPECT_EQ(b[0]["score"], a[0]["score"]);
  EXPECT_EQ(b[0]["bbox"], a[0]["bbox"]);
}

// --precision bf16 runs where the CPU has AVX512-BF16 (the same top detection as fp32, within
// bf16's rounding: 0.023 in score on these random reference weights, whose activations are large;
// the trained model's agreement is test_gemm_bf16's) and is refused with the reason elsewhere.
TEST_F(DetectTool, Bf16PrecisionRunsOrIsRefusedWithTheReason) {
  const fs::path fp32 = dir_ / "fp32.json", bf16 = dir_ / "bf16.json";
  ToolRun r = run("--quiet --out " + fp32.string() + " " + kFrame);
  ASSERT_EQ(r.status, 0) << r.output;
  r = run("--quiet --precision bf16 --out " + bf16.string() + " " + kFrame);
  if (!jfd3::precision_supported(jfd3::Precision::kBfloat16)) {
    EXPECT_EQ(r.status, 1) << r.output;
    EXPECT_NE(r.output.find("AVX512-BF16"), std::string::npos) << r.output;
    return;
  }
  ASSERT_EQ(r.status, 0) << r.output;
  const json a = read_json(fp32), b = read_json(bf16);
  ASSERT_FALSE(a.empty());
  ASSERT_EQ(a.size(), b.size());
  EXPECT_NEAR(a[0]["score"].get<double>(), b[0]["score"].get<double>(), 0.05);
  for (int k = 0; k < 4; ++k) {
    EXPECT_NEAR(a[0]["bbox"][k].get<double>(), b[0]["bbox"][k].get<double>(), 1.0) << k;
  }
}

}  // namespace
