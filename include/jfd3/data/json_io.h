// File I/O shared by the data tools (jfd3_blur, jfd3_eval): JSON reading with record-level error
// messages, and atomic writes (temporary file in the same folder, then rename), so that an
// interrupted run never leaves a half-written file under its final name.
#pragma once

#include <cstdint>
#include <string>
#include <vector>

#include <nlohmann/json.hpp>
#include <opencv2/core.hpp>

namespace jfd3 {
namespace data {

// Reads and parses a JSON file. Python's json module writes the non-standard tokens NaN, Infinity
// and -Infinity; they are accepted here (outside strings) and stand for the strings "NaN",
// "Infinity" and "-Infinity" in the result, so that json_number() can report "is NaN" for the
// record at fault instead of a bare syntax error.
// Throws jfd3::Error(path, ...) when the file cannot be read or is not JSON (with line and column).
nlohmann::json read_json_file(const std::string& path);

// The number in `value`. `what` names the field for the message ("bbox width"); the message says
// "<what> is NaN", "<what> is infinite", "<what> is missing" or "<what> is not a number (string)".
// Throws jfd3::Error("", message); callers prefix the file and the record.
double json_number(const nlohmann::json& value, const std::string& what);
// As json_number, and the value must be an integer (as COCO ids are).
int64_t json_integer(const nlohmann::json& value, const std::string& what);

// Writes `bytes` to `path` atomically: `path`.tmp.<pid> is written and flushed, then renamed over
// `path`. Creates missing parent folders. Throws jfd3::Error(path, ...) on failure.
void write_file_atomic(const std::string& path, const std::string& bytes);
// JSON text (indent < 0: compact, one line) written with write_file_atomic.
void write_json_atomic(const std::string& path, const nlohmann::json& value, int indent = 1);
// Encodes with cv::imencode by the extension of `path` (".png": lossless at any depth) and writes
// with write_file_atomic.
void write_image_atomic(const std::string& path, const cv::Mat& image);

// Reads an image with its depth and channels unchanged (cv::IMREAD_UNCHANGED).
// Throws jfd3::Error(path, ...) if it is missing or cannot be decoded.
cv::Mat read_image(const std::string& path);

// `path` if absolute, else `root`/`path` (root may be empty).
std::string join_path(const std::string& root, const std::string& path);
// The folder part of `path` ("" if none).
std::string parent_folder(const std::string& path);

}  // namespace data
}  // namespace jfd3
