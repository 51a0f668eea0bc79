// The jfd3_blur and jfd3_eval executables end to end: exit status, messages, files written (and
// not written on failure), and the fixture's hand-computed metrics. Each tool start costs a few
// hundred ms on a loaded machine, so the rest runs the same library calls in-process.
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

#include "jfd3/data/blur_dataset.h"
#include "jfd3/data/coco.h"
#include "jfd3/data/eval_report.h"
#include "jfd3/data/json_io.h"
#include "jfd3/error.h"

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
  const Result r = run(kFixtures + "/gt.json " + path("gt_dt.json") + " --json " + path("a.json"));
  ASSERT_EQ(r.rc, 0) << r.err;
  const json j = json::parse(slurp(path("a.json")));
  for (const char* key : {"AP", "AP50", "AP75", "AR100", "AR50"}) {
    EXPECT_NEAR(j["all"][key].get<double>(), 1.0, 1e-12) << key;
  }
  const jfd3::data::CocoDataset gt = jfd3::data::read_coco_gt(kFixtures + "/gt.json");
  const jfd3::data::EvalReport empty = jfd3::data::evaluate_report(gt, {}, {"blur_level"});
  EXPECT_EQ(empty.overall.all.AP, 0.0);
  EXPECT_EQ(empty.overall.all.AR100, 0.0);
  EXPECT_EQ(empty.overall.per_class[1].AP, 0.0);           // bird
  EXPECT_EQ(empty.by[0].groups[0].per_class[1].AP, -1.0);  // severe: no bird there
}

TEST_F(Tools, EvalBadInputFailsAndWritesNothing) {
  const std::string gt = kFixtures + "/gt.json", out = path("never.json");
  Result r = run(gt + " " + kFixtures + "/dt_nan.json --json " + out + " --plot " + path("p.png"));
  EXPECT_EQ(r.rc, 1);
  EXPECT_NE(r.err.find("dt_nan.json: record 1 (image_id 2): bbox width is NaN"), std::string::npos)
      << r.err;
  EXPECT_FALSE(fs::exists(out));
  EXPECT_FALSE(fs::exists(path("p.png")));
  EXPECT_EQ(run(gt + " " + kFixtures + "/dt.json --bogus").rc, 2);  // usage

  // The same checks the tool relies on, in-process.
  auto message_of = [](auto f) -> std::string {
    try {
      f();
    } catch (const jfd3::Error& e) {
      return e.what();
    }
    return "(no error)";
  };
  const jfd3::data::CocoDataset g = jfd3::data::read_coco_gt(gt);
  EXPECT_NE(message_of([&] {
              jfd3::data::read_coco_results(kFixtures + "/dt_unknown_image.json", g);
            }).find("dt_unknown_image.json: record 1 (image_id 123): image_id 123 is not an image"),
            std::string::npos);
  EXPECT_NE(message_of([&] {
              jfd3::data::read_coco_results(kFixtures + "/malformed.json", g);
            }).find("malformed.json: malformed JSON: parse error at line 3"),
            std::string::npos);
  EXPECT_NE(message_of([&] {
              jfd3::data::read_coco_gt(path("missing_gt.json"));
            }).find("missing_gt.json: cannot open"),
            std::string::npos);
  EXPECT_NE(message_of([&] {
              jfd3::data::evaluate_report(g, {}, {"no_such_attribute"});
            }).find("no image has the attribute \"no_such_attribute\""),
            std::string::npos);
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
  Result r = blur("--split " + labels +
                  " --videos IR_AIRPLANE_005 --step 100 --max-frames 3 "
                  "--mono --length-max 128 --seed 1 --progress 0 --out " +
                  path("ds"));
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
    const cv::Mat b =
        cv::imread(path("ds/" + im["file_name"].get<std::string>()), cv::IMREAD_UNCHANGED);
    EXPECT_EQ(b.channels(), 1);
    EXPECT_EQ(b.cols, 320);
  }
  ASSERT_EQ(j["annotations"].size(), boxes);
  EXPECT_EQ(j["annotations"][0]["bbox"][0].get<double>(), video["frames"][0][0][0].get<double>());
  EXPECT_EQ(j["annotations"][0]["category_id"].get<int>(), video["frames"][0][0][4].get<int>() + 1);
  EXPECT_EQ(j["categories"][0]["name"], "drone");

  // The perfect baseline and the SCR report on it, in-process.
  const jfd3::data::CocoDataset gt = jfd3::data::read_coco_gt(path("ds/annotations.json"));
  const auto dt = jfd3::data::parse_coco_results(jfd3::data::gt_as_results(gt), "gt-as-dt", gt);
  EXPECT_NEAR(jfd3::data::evaluate_report(gt, dt, {}).overall.all.AP, 1.0, 1e-12);
  jfd3::data::ScrOptions scr_options;
  scr_options.progress_every = 0;
  const json scr = jfd3::data::scr_report(gt, scr_options);
  EXPECT_EQ(scr["all"]["boxes"].get<size_t>(), boxes);
  EXPECT_TRUE(scr["all"]["sharp"]["mean"].is_number());
  EXPECT_TRUE(scr["by"].contains("blur_level"));
}

TEST_F(Tools, BlurBadInputNamesTheRecordAndWritesNoDataset) {
  // A COCO image file that is missing: the run stops, no annotations.json appears.
  const std::string coco =
      write("coco.json", R"({"images": [{"id": 4, "file_name": "gone.png"}], "categories": []})");
  const Result r = blur("--coco " + coco + " --out " + path("o"));
  EXPECT_EQ(r.rc, 1);
  EXPECT_NE(r.err.find("coco.json: images record 0 (id 4): "), std::string::npos) << r.err;
  EXPECT_NE(r.err.find("gone.png: image file not found"), std::string::npos) << r.err;
  EXPECT_FALSE(fs::exists(path("o/annotations.json")));

  // The sources' checks, in-process.
  auto message_of = [](const jfd3::data::SourceSpec& spec) -> std::string {
    try {
      jfd3::data::open_frame_source(spec);
    } catch (const jfd3::Error& e) {
      return e.what();
    }
    return "(no error)";
  };
  jfd3::data::SourceSpec spec;
  spec.kind = jfd3::data::SourceSpec::Kind::kCoco;
  spec.path = path("nope.json");
  EXPECT_NE(message_of(spec).find("nope.json: cannot open"), std::string::npos);
  spec.kind = jfd3::data::SourceSpec::Kind::kVideoLabels;
  spec.path = write("labels.json",
                    R"({"categories": ["drone"], "videos": [{"video": "V1", "file": "v1.mp4",
                        "frames": [[], [[1, 2, -3, 4, 0]]]}]})");
  EXPECT_EQ(message_of(spec), spec.path +
                                  ": videos record 0 (V1) frame 1 box 0: bbox "
                                  "width/height is negative");
  spec.path = write("labels2.json",
                    R"({"categories": ["drone"], "videos": [{"video": "V1", "file": "v1.mp4",
                        "frames": [[[1, 2, 3, 4, 7]]]}]})");
  EXPECT_EQ(message_of(spec), spec.path +
                                  ": videos record 0 (V1) frame 0 box 0: category 7 is "
                                  "not an index of \"categories\"");
  spec.path = write("labels3.json", R"({"categories": ["drone"], "videos": [{"video": "V1",
                                       "file": "v1.mp4", "frames": [[[1, 2, 3, 4, 0]]]}]})");
  EXPECT_NE(message_of(spec).find("videos record 0 (V1): video file "), std::string::npos);
  spec.videos = {"V2"};
  EXPECT_NE(message_of(spec).find("no video named \"V2\""), std::string::npos);
}

}  // namespace
