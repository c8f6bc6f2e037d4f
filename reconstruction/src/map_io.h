// File I/O of the reconstruction: frames in (a PGM fast path beside OpenCV's
// decoders), maps out (EXR through OpenEXR directly, PNG through OpenCV),
// every file written straight into the camera's temporary directory (the
// directory is renamed into place whole, so files need no names of their own
// to hide behind), its writeback started while it is written and flushed to
// disk before the call returns.
#pragma once

#include <filesystem>
#include <string>
#include <string_view>
#include <vector>

#include <opencv2/core.hpp>

#include "polarig/common/result.h"

namespace polarig::reconstruction::detail {

// Fresh buffers of tens of MB fault in 4 KiB pages on first touch (on the
// benchmark VM more than the arithmetic); this asks for transparent huge
// pages on `m`'s untouched memory ("madvise" mode, Debian's default).
// Advisory: a failure changes nothing but speed.
void adviseHugePages(const cv::Mat& m);
// m.create(rows, cols, type), advised as above when it allocates.
void createHuge(cv::Mat& m, int rows, int cols, int type);

// OpenEXR compressions the maps may use: lossless ones only (the contract's
// float32 maps keep every bit). Unknown names: InvalidParams naming them.
Result<int> exrCompressionId(const std::string& name);

// Writes a CV_32FC1 (channel "Y") or CV_32FC3 map (OpenCV channel order
// z, y, x written as the file's B, G, R, so R, G, B = x, y, z) as a float32
// scan-line EXR with `compression` (from exrCompressionId), then fdatasync.
Status writeExrFloat(const std::filesystem::path& path, const cv::Mat& map, int compression);

// Writes `bytes` to a new file `path` and fdatasyncs it.
Status writeSynced(const std::filesystem::path& path, std::string_view bytes);

// A binary PGM (P5, maxval < 65536) decoded straight into a CV_16UC1 Mat
// (one read, one byte swap); anything else returns an empty Mat with
// `handled` false so the caller can use OpenCV. A PGM that is truncated or
// whose header is malformed is an error naming the file.
Result<cv::Mat> readPgm(const std::filesystem::path& path, const std::string& label, bool& handled);

}  // namespace polarig::reconstruction::detail
