// The safetensors reader: files written by the PyTorch reference load, and every kind of damaged or
// lying file is refused with a message naming the problem (never a crash or an out-of-bounds read).
#include <gtest/gtest.h>

#include <cstring>
#include <fstream>
#include <string>
#include <vector>

#include "jfd3/error.h"
#include "jfd3/safetensors.h"

namespace {

using jfd3::DType;
using jfd3::SafetensorsFile;

// Builds a safetensors byte string from a JSON header and a data buffer.
std::vector<uint8_t> make_file(const std::string& header, const std::vector<uint8_t>& data) {
  std::vector<uint8_t> out(8 + header.size() + data.size());
  const uint64_t n = header.size();
  for (int i = 0; i < 8; ++i) out[i] = static_cast<uint8_t>(n >> (8 * i));
  std::memcpy(out.data() + 8, header.data(), header.size());
  if (!data.empty()) std::memcpy(out.data() + 8 + header.size(), data.data(), data.size());
  return out;
}

std::vector<uint8_t> floats_to_bytes(const std::vector<float>& v) {
  std::vector<uint8_t> out(v.size() * 4);
  std::memcpy(out.data(), v.data(), out.size());
  return out;
}

// A valid two-tensor file: "a" F32 [2, 3] = 0..5, "b" F16 [2] = {1.0, -2.5}.
std::vector<uint8_t> valid_file() {
  std::vector<uint8_t> data = floats_to_bytes({0, 1, 2, 3, 4, 5});
  const uint8_t f16[] = {0x00, 0x3c, 0x00, 0xc1};  // 1.0, -2.5 in IEEE half
  data.insert(data.end(), f16, f16 + 4);
  return make_file(R"({"__metadata__":{"format":"jfd3"},)"
                   R"("a":{"dtype":"F32","shape":[2,3],"data_offsets":[0,24]},)"
                   R"("b":{"dtype":"F16","shape":[2],"data_offsets":[24,28]}})",
                   data);
}

std::string parse_error(std::vector<uint8_t> bytes) {
  try {
    SafetensorsFile::parse(std::move(bytes), "test.safetensors");
  } catch (const jfd3::Error& e) {
    return e.what();
  }
  return "";
}

TEST(Safetensors, ParsesValidFile) {
  const SafetensorsFile f = SafetensorsFile::parse(valid_file(), "mem");
  EXPECT_EQ(f.metadata().at("format"), "jfd3");
  ASSERT_TRUE(f.contains("a"));
  EXPECT_EQ(f.find("a")->dtype, DType::kF32);
  EXPECT_EQ(f.read_float("a", {2, 3}), (std::vector<float>{0, 1, 2, 3, 4, 5}));
  EXPECT_EQ(f.read_float("b", {2}), (std::vector<float>{1.0f, -2.5f}));
  EXPECT_EQ(f.names(), (std::vector<std::string>{"a", "b"}));
}

TEST(Safetensors, RequireNamesTheTensorAndBothShapes) {
  const SafetensorsFile f = SafetensorsFile::parse(valid_file(), "mem");
  try {
    f.require("a", {3, 2});
    FAIL() << "wrong shape accepted";
  } catch (const jfd3::Error& e) {
    EXPECT_NE(std::string(e.what()).find("'a'"), std::string::npos) << e.what();
    EXPECT_NE(std::string(e.what()).find("[2, 3]"), std::string::npos) << e.what();
    EXPECT_NE(std::string(e.what()).find("[3, 2]"), std::string::npos) << e.what();
  }
  try {
    f.require("backbone.stem.stem1.conv.weight", {16, 3, 3, 3});
    FAIL() << "missing tensor accepted";
  } catch (const jfd3::Error& e) {
    EXPECT_NE(std::string(e.what()).find("missing"), std::string::npos) << e.what();
    EXPECT_NE(std::string(e.what()).find("backbone.stem.stem1.conv.weight"), std::string::npos);
  }
}

TEST(Safetensors, EveryTruncationIsRefused) {
  const std::vector<uint8_t> full = valid_file();
  for (std::size_t len = 0; len < full.size(); ++len) {
    std::vector<uint8_t> cut(full.begin(), full.begin() + len);
    EXPECT_NE(parse_error(cut), "") << "a file truncated to " << len << " bytes was accepted";
  }
}

TEST(Safetensors, LyingHeadersAreRefused) {
  const std::vector<uint8_t> data = floats_to_bytes({1, 2, 3, 4});
  struct Case {
    const char* header;
    const char* expect;  // a piece of the message
  } cases[] = {
      {R"({"a":{"dtype":"F32","shape":[4],"data_offsets":[0,32]}})", "outside"},
      {R"({"a":{"dtype":"F32","shape":[8],"data_offsets":[0,16]}})", "needs 32"},
      {R"({"a":{"dtype":"F32","shape":[4],"data_offsets":[16,0]}})", "outside"},
      {R"({"a":{"dtype":"Q4","shape":[4],"data_offsets":[0,16]}})", "unsupported dtype"},
      {R"({"a":{"dtype":"F32","shape":[-4],"data_offsets":[0,16]}})", "non-negative"},
      {R"({"a":{"dtype":"F32","shape":[4294967296,4294967296],"data_offsets":[0,16]}})",
       "too large"},
      {R"({"a":{"dtype":"F32","shape":[4]}})", "data_offsets"},
      {R"({"a":{"dtype":"F32","shape":[2],"data_offsets":[0,8]},)"
       R"("b":{"dtype":"F32","shape":[2],"data_offsets":[4,12]}})",
       "overlaps"},
      {R"({"a":{"dtype":"F32","shape":[4],"data_offsets":[0,16]})", "not valid JSON"},
      {R"([1,2,3])", "not a JSON object"},
      {R"({"__metadata__":{"n":3}})", "not a string"},
  };
  for (const Case& c : cases) {
    const std::string msg = parse_error(make_file(c.header, data));
    EXPECT_NE(msg.find(c.expect), std::string::npos)
        << "header " << c.header << " gave '" << msg << "', expected to mention " << c.expect;
  }
  // A header length field larger than the whole file.
  std::vector<uint8_t> bad = make_file("{}", data);
  bad[5] = 0x7f;
  EXPECT_NE(parse_error(bad).find("exceeds the file"), std::string::npos);
}

TEST(Safetensors, MissingFileIsAClearError) {
  try {
    SafetensorsFile::load("/nonexistent/model.safetensors");
    FAIL();
  } catch (const jfd3::Error& e) {
    EXPECT_NE(std::string(e.what()).find("/nonexistent/model.safetensors"), std::string::npos);
  }
}

// The reference weights written by training/jfd3/safetensors_io.py load with the right metadata,
// dtypes (float32, int64 reg_scale, bool valid_mask) and values of the constants.
TEST(Safetensors, ReadsTheReferenceModelWrittenByPython) {
  const SafetensorsFile f =
      SafetensorsFile::load(std::string(JFD3_GOLDEN_DIR) + "/reference_model.safetensors");
  EXPECT_EQ(f.metadata().at("format"), "jfd3");
  EXPECT_EQ(f.metadata().at("arch"), "jfd3-n");
  EXPECT_EQ(f.metadata().at("num_classes"), "1");
  EXPECT_EQ(f.find("backbone.stem.stem1.conv.weight")->dtype, DType::kF32);
  f.require("backbone.stem.stem1.conv.weight", {16, 3, 3, 3});
  f.require("decoder.dec_score_head.2.weight", {1, 128});
  EXPECT_EQ(f.read_float("decoder.up", {1}), std::vector<float>{0.5f});
  EXPECT_EQ(f.find("decoder.reg_scale")->dtype, DType::kI64);
  EXPECT_EQ(f.read_float("decoder.reg_scale", {1}), std::vector<float>{4.0f});
  EXPECT_EQ(f.find("decoder.valid_mask")->dtype, DType::kBool);
  EXPECT_EQ(f.read_float("backbone.guide.frm.HPF.cutoff", {}), std::vector<float>{0.5f});
  // 3,760,907 parameters + 52,292 buffer elements + 92 num_batches_tracked + the duplicated
  // decoder.decoder.{up,reg_scale} (2) at C = 1 (jfd3_spec.md §2.8).
  int64_t total = 0;
  for (const std::string& name : f.names()) total += f.find(name)->numel();
  EXPECT_EQ(total, 3760907 + 52292 + 92 + 2);
}

// The golden input written by training/jfd3/golden.py has the documented shape and finite values.
TEST(Safetensors, ReadsGoldenTensors) {
  const SafetensorsFile f =
      SafetensorsFile::load(std::string(JFD3_GOLDEN_DIR) + "/golden_128x160.safetensors");
  const std::vector<float> input = f.read_float("input", {1, 3, 128, 160});
  for (float v : input) {
    ASSERT_GE(v, 0.0f);
    ASSERT_LE(v, 1.0f);
  }
  ASSERT_TRUE(f.contains("fdd.F5"));
  f.require("fdd.F5", {1, 3, 128, 160});
  f.require("backbone.C5", {1, 1024, 4, 5});
}

}  // namespace
