// The jfd3_blur and jfd3_eval executables end to end: exit status, messages, files written (and
// not written on failure), and the fixture's hand-computed metrics.
//
// test/fixtures/eval: gt.json has 3 images (1 severe, 2-3 mild), drone boxes in images 1 and 2,
// a bird box in image 2. dt.json, by score: drone FP in image 3 (.95), drone TP image 1 (.9),
// drone TP image 2 (.8), its duplicate (.7, FP), bird TP (.6). Boxes are exact, so every IoU
// threshold agrees.
//   drone: FP TP TP FP -> recall 0 .5 1 1, precision 0 .5 .667 .5 -> interpolated .667 up to
//          recall 1: AP 2/3.  bird: AP 1.  all: 5/6.
//   severe (image 1): drone TP -> 1; bird has no GT (-1) -> all 1.
//   mild (images 2, 3): drone FP TP FP -> recall 0 1 1, precision 0 .5 .333 -> .5; bird 1 ->
//          all .75.
#include <gtest/gtest.h>

#include <cstdio>
#include <cstdlib>
#include <filesystem>
#include <fstream>
#include <sstream>
#include <string>

#include <unistd.h>

#include <nlohmann/json.hpp>
#include <opencv2/imgcodecs.hpp>

namespace fs = std::filesystem;
using nlohmann::json;

namespace {

const std::string kFixtures = JFD3_EVAL_FIXTURES;

std::string data_dir() {
  const char* env = std::getenv("JFD3_DATA_DIR");
  return env && *env ? env : JFD3_SHARED_DATA;
}

std::string slurp(const std::string& path) {
  std::ifstream in(path, std::ios::binary);
  std::stringstream ss;
  ss << in.rdbuf();
  return ss.str();
}

class Tools : public ::testing::Test {
 protected:
  void SetUp() override {
    dir_ = fs::path(::testing::TempDir()) /
           ("jfd3_tools_" + std::to_string(::getpid()) + "_" +
            ::testing::UnitTest::GetInstance()->current_test_info()->name());
    fs::remove_all(dir_);
    fs::create_directories(dir_);
  }
  void TearDown() override { fs::remove_all(dir_); }

  struct Result {
    int rc;
    std::string out, err;
  };
  Result run(const std::string& args, const std::string& program = JFD3_EVAL_BIN) {
    const std::string out = (dir_ / "stdout.txt").string(), err = (dir_ / "stderr.txt").string();
    const int status = std::system((program + " " + args + " >" + out + " 2>" + err).c_str());
    return {WIFEXITED(status) ? WEXITSTATUS(status) : -1, slurp(out), slurp(err)};
  }
  Result blur(const std::string& args) { return run(args, JFD3_BLUR_BIN); }
  std::string path(const std::string& name) const { return (dir_ / name).string(); }
  std::string write(const std::string& name, const std::string& text) {
    std::ofstream(path(name)) << text;
    return path(name);
  }

  fs::path dir_;
};

TEST_F(Tools, EvalFixtureTableJsonAndPlot) {
  const Result r = run(kFixtures + "/gt.json " + kFixtures + "/dt.json --by blur_level --json " +
                       path("m.json") + " --plot " + path("pr.png"));
  ASSERT_EQ(r.rc, 0) << r.err;
  EXPECT_NE(r.out.find("AP50   AR50     AP     AR"), std::string::npos) << r.out;
  EXPECT_NE(r.out.find("by blur_level"), std::string::npos) << r.out;
  const json j = json::parse(slurp(path("m.json")));
  EXPECT_NEAR(j["all"]["AP"].get<double>(), 5.0 / 6.0, 1e-12);
  EXPECT_NEAR(j["all"]["AP50"].get<double>(), 5.0 / 6.0, 1e-12);
  EXPECT_NEAR(j["all"]["AR100"].get<double>(), 1.0, 1e-12);
  EXPECT_NEAR(j["per_class"]["drone"]["AP"].get<double>(), 2.0 / 3.0, 1e-12);
  EXPECT_NEAR(j["per_class"]["bird"]["AP"].get<double>(), 1.0, 1e-12);
  EXPECT_NEAR(j["by"]["blur_level"]["severe"]["all"]["AP"].get<double>(), 1.0, 1e-12);
  EXPECT_EQ(j["by"]["blur_level"]["severe"]["per_class"]["bird"]["AP"].get<double>(), -1.0);
  EXPECT_NEAR(j["by"]["blur_level"]["mild"]["all"]["AP"].get<double>(), 0.75, 1e-12);
  EXPECT_EQ(j["by"]["blur_level"]["mild"]["all"]["images"].get<int>(), 2);
  const cv::Mat plot = cv::imread(path("pr.png"));
  EXPECT_EQ(plot.cols, 900);
  EXPECT_EQ(plot.rows, 700);
}

TEST_F(Tools, TrivialBaselines) {
  // The ground truth as detections: AP 1 for every class; nothing: AP 0.
  ASSERT_EQ(run("--gt-as-dt " + path("gt_dt.json") + " " + kFixtures + "/gt.json").rc, 0);
  Result r = run(kFixtures + "/gt.json " + path("gt_dt.json") + " --json " + path("a.json"));
  ASSERT_EQ(r.rc, 0) << r.err;
  json j = json::parse(slurp(path("a.json")));
  for (const char* key : {"AP", "AP50", "AP75", "AR100", "AR50"}) {
    EXPECT_NEAR(j["all"][key].get<double>(), 1.0, 1e-12) << key;
  }
  r = run(kFixtures + "/gt.json " + write("empty.json", "[]") + " --json " + path("b.json"));
  ASSERT_EQ(r.rc, 0) << r.err;
  j = json::parse(slurp(path("b.json")));
  EXPECT_EQ(j["all"]["AP"].get<double>(), 0.0);
  EXPECT_EQ(j["all"]["AR100"].get<double>(), 0.0);
  EXPECT_EQ(j["per_class"]["bird"]["AP"].get<double>(), 0.0);
}

TEST_F(Tools, EvalBadInputFailsAndWritesNothing) {
  const std::string gt = kFixtures + "/gt.json", out = path("never.json");
  Result r = run(gt + " " + kFixtures + "/dt_nan.json --json " + out);
  EXPECT_EQ(r.rc, 1);
  EXPECT_NE(r.err.find("dt_nan.json: record 1 (image_id 2): bbox width is NaN"), std::string::npos)
      << r.err;
  r = run(gt + " " + kFixtures + "/dt_unknown_image.json --json " + out);
  EXPECT_EQ(r.rc, 1);
  EXPECT_NE(r.err.find("dt_unknown_image.json: record 1 (image_id 123): image_id 123 is not an "
                       "image of"),
            std::string::npos)
      << r.err;
  r = run(gt + " " + kFixtures + "/malformed.json --json " + out);
  EXPECT_EQ(r.rc, 1);
  EXPECT_NE(r.err.find("malformed.json: malformed JSON: parse error at line 3"), std::string::npos)
      << r.err;
  r = run(path("missing_gt.json") + " " + kFixtures + "/dt.json --json " + out);
  EXPECT_EQ(r.rc, 1);
  EXPECT_NE(r.err.find("missing_gt.json: cannot open"), std::string::npos) << r.err;
  r = run(gt + " " + kFixtures + "/dt.json --by no_such_attribute --json " + out);
  EXPECT_EQ(r.rc, 1);
  EXPECT_NE(r.err.find("no image has the attribute \"no_such_attribute\""), std::string::npos);
  EXPECT_FALSE(fs::exists(out));
  EXPECT_EQ(run(gt).rc, 2);  // usage
  EXPECT_EQ(run(gt + " " + kFixtures + "/dt.json --bogus").rc, 2);
}

TEST_F(Tools, BlurImageFolderKeepsDepthAndIsDeterministic) {
  fs::create_directories(path("in/sub"));
  cv::Mat a8(40, 48, CV_8U), a16(40, 48, CV_16U);
  cv::randu(a8, 0, 255);
  cv::randu(a16, 0, 60000);
  ASSERT_TRUE(cv::imwrite(path("in/a8.png"), a8));
  ASSERT_TRUE(cv::imwrite(path("in/sub/a16.png"), a16));
  const std::string common = "--images " + path("in") +
                             " --levels none --length-min 5 --length-max 9 --seed 3 --copies 2 "
                             "--noise-sigma 1 --progress 0 --out ";
  Result r = blur(common + path("out1"));
  ASSERT_EQ(r.rc, 0) << r.err;
  EXPECT_NE(r.out.find("2 sharp frames -> 4 blurred images"), std::string::npos) << r.out;
  ASSERT_EQ(blur(common + path("out2")).rc, 0);
  const json j = json::parse(slurp(path("out1/annotations.json")));
  ASSERT_EQ(j["images"].size(), 4u);
  EXPECT_EQ(j["images"][2]["file_name"], "blurred/sub/a16_b0.png");
  EXPECT_EQ(j["images"][2]["sharp_file"], "sharp/sub/a16.png");
  for (const json& im : j["images"]) {
    for (const char* key : {"blur_level", "psnr", "kernel", "width", "height"}) {
      EXPECT_TRUE(im.contains(key)) << key;
    }
    const std::string f = im["file_name"];
    EXPECT_EQ(slurp(path("out1/" + f)), slurp(path("out2/" + f))) << f;  // same bytes
  }
  const cv::Mat b16 = cv::imread(path("out1/blurred/sub/a16_b1.png"), cv::IMREAD_UNCHANGED);
  EXPECT_EQ(b16.type(), CV_16U);
  EXPECT_EQ(cv::imread(path("out1/sharp/sub/a16.png"), cv::IMREAD_UNCHANGED).type(), CV_16U);
  EXPECT_TRUE(fs::exists(path("out1/summary.json")));
}

TEST_F(Tools, BlurRealVideoLabelsThenEvaluate) {
  const std::string labels = data_dir() + "/svanstrom_ir/val.json";
  ASSERT_TRUE(fs::exists(labels)) << "real data not found: " << labels
                                  << " (expects ../shared/data beside the repository; set "
                                     "JFD3_DATA_DIR)";
  Result r = blur("--split " + labels + " --videos IR_AIRPLANE_005 --step 100 --max-frames 3 "
                  "--mono --length-max 128 --seed 1 --progress 0 --out " + path("ds"));
  ASSERT_EQ(r.rc, 0) << r.err;
  const json j = json::parse(slurp(path("ds/annotations.json")));
  const json src = json::parse(slurp(labels));
  json video;
  for (const json& v : src["videos"]) {
    if (v["video"] == "IR_AIRPLANE_005") video = v;
  }
  ASSERT_EQ(j["images"].size(), 3u);
  size_t boxes = 0;
  for (size_t i = 0; i < 3; ++i) {
    const json& im = j["images"][i];
    EXPECT_EQ(im["frame_index"].get<int>(), static_cast<int>(100 * i));
    EXPECT_EQ(im["video"], "IR_AIRPLANE_005");
    EXPECT_EQ(im["video_class"], video["video_class"]);
    EXPECT_EQ(im["distance_bin"], video["distance_bin"]);
    EXPECT_TRUE(im.contains("target_level"));
    boxes += video["frames"][100 * i].size();
    const cv::Mat b = cv::imread(path("ds/" + im["file_name"].get<std::string>()),
                                 cv::IMREAD_UNCHANGED);
    EXPECT_EQ(b.channels(), 1);
    EXPECT_EQ(b.cols, 320);
  }
  ASSERT_EQ(j["annotations"].size(), boxes);
  EXPECT_EQ(j["annotations"][0]["bbox"][0].get<double>(), video["frames"][0][0][0].get<double>());
  EXPECT_EQ(j["annotations"][0]["category_id"].get<int>(),
            video["frames"][0][0][4].get<int>() + 1);
  EXPECT_EQ(j["categories"][0]["name"], "drone");

  ASSERT_EQ(run("--gt-as-dt " + path("dt.json") + " " + path("ds/annotations.json")).rc, 0);
  r = run(path("ds/annotations.json") + " " + path("dt.json") + " --json " + path("m.json"));
  ASSERT_EQ(r.rc, 0) << r.err;
  EXPECT_NEAR(json::parse(slurp(path("m.json")))["all"]["AP"].get<double>(), 1.0, 1e-12);
  r = run("--scr " + path("ds/annotations.json") + " --json " + path("scr.json"));
  ASSERT_EQ(r.rc, 0) << r.err;
  const json scr = json::parse(slurp(path("scr.json")));
  EXPECT_EQ(scr["all"]["boxes"].get<size_t>(), boxes);
  EXPECT_TRUE(scr["all"]["sharp"]["mean"].is_number());
  EXPECT_TRUE(scr["by"].contains("blur_level"));
}

TEST_F(Tools, BlurBadInputNamesTheRecordAndWritesNoDataset) {
  Result r = blur("--coco " + path("nope.json") + " --out " + path("o"));
  EXPECT_EQ(r.rc, 1);
  EXPECT_NE(r.err.find("nope.json: cannot open"), std::string::npos) << r.err;
  const std::string labels = write(
      "labels.json",
      R"({"categories": ["drone"], "videos": [{"video": "V1", "file": "v1.mp4",
          "frames": [[[1, 2, -3, 4, 0]]]}]})");
  r = blur("--split " + labels + " --out " + path("o"));
  EXPECT_EQ(r.rc, 1);
  EXPECT_NE(r.err.find("labels.json: videos record 0 (V1) frame 0 box 0: bbox width/height is "
                       "negative"),
            std::string::npos)
      << r.err;
  const std::string no_video = write(
      "labels2.json", R"({"categories": ["drone"], "videos": [{"video": "V1", "file": "v1.mp4",
                          "frames": [[[1, 2, 3, 4, 0]]]}]})");
  r = blur("--split " + no_video + " --out " + path("o"));
  EXPECT_EQ(r.rc, 1);
  EXPECT_NE(r.err.find("video file"), std::string::npos) << r.err;
  // A COCO image file that is missing: the run stops, no annotations.json appears.
  const std::string coco = write(
      "coco.json", R"({"images": [{"id": 4, "file_name": "gone.png"}], "categories": []})");
  r = blur("--coco " + coco + " --out " + path("o"));
  EXPECT_EQ(r.rc, 1);
  EXPECT_NE(r.err.find("coco.json: images record 0 (id 4): "), std::string::npos) << r.err;
  EXPECT_NE(r.err.find("gone.png: image file not found"), std::string::npos) << r.err;
  EXPECT_FALSE(fs::exists(path("o/annotations.json")));
  EXPECT_EQ(blur("--images " + path("x")).rc, 2);  // no --out: usage
}

}  // namespace
