#include "files.h"

#include <sys/resource.h>
#include <sys/stat.h>
#include <sys/syscall.h>
#include <unistd.h>

#include <cerrno>
#include <cstdio>
#include <ctime>
#include <fstream>
#include <future>
#include <list>
#include <map>
#include <mutex>
#include <vector>

#include <opencv2/core.hpp>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>

namespace polarig::protocol::detail {
namespace fs = std::filesystem;

namespace {

int hexValue(char c) {
  if (c >= '0' && c <= '9') return c - '0';
  if (c >= 'a' && c <= 'f') return c - 'a' + 10;
  if (c >= 'A' && c <= 'F') return c - 'A' + 10;
  return -1;
}

// True when `p` (canonical) is `root` (canonical) or below it, component-wise.
bool isUnder(const fs::path& p, const fs::path& root) {
  auto pi = p.begin();
  for (auto ri = root.begin(); ri != root.end(); ++ri, ++pi)
    if (pi == p.end() || *pi != *ri) return false;
  return true;
}

Resolved refuse(int status, std::string reason) {
  Resolved r;
  r.status = status;
  r.reason = std::move(reason);
  return r;
}

}  // namespace

std::optional<std::string> percentDecode(std::string_view s) {
  std::string out;
  out.reserve(s.size());
  for (std::size_t i = 0; i < s.size(); ++i) {
    if (s[i] != '%') {
      out.push_back(s[i]);
      continue;
    }
    if (i + 2 >= s.size()) return std::nullopt;
    const int hi = hexValue(s[i + 1]);
    const int lo = hexValue(s[i + 2]);
    if (hi < 0 || lo < 0) return std::nullopt;
    out.push_back(static_cast<char>(hi * 16 + lo));
    i += 2;
  }
  return out;
}

Resolved resolveUnder(const fs::path& root, std::string_view encoded) {
  if (root.empty()) return refuse(404, "no storage root");
  std::vector<std::string> parts;
  std::size_t start = 0;
  for (;;) {
    const std::size_t slash = encoded.find('/', start);
    const std::string_view raw = encoded.substr(start, slash == std::string_view::npos ? encoded.npos : slash - start);
    auto part = percentDecode(raw);
    if (!part) return refuse(400, "bad percent-encoding");
    if (part->find('/') != std::string::npos || part->find('\0') != std::string::npos ||
        part->find('\\') != std::string::npos)
      return refuse(400, "an encoded separator or NUL in the path");
    if (part->empty()) return refuse(404, "empty path component (absolute or doubled '/')");
    if ((*part)[0] == '.') return refuse(404, "dot components and dotfiles are not served");
    parts.push_back(std::move(*part));
    if (slash == std::string_view::npos) break;
    start = slash + 1;
  }
  std::error_code ec;
  const fs::path base = fs::canonical(root, ec);
  if (ec) return refuse(404, "storage root missing");
  fs::path p = base;
  for (const auto& part : parts) p /= part;
  const fs::path real = fs::canonical(p, ec);
  if (ec) return refuse(404, "no such file");
  if (!isUnder(real, base)) return refuse(404, "outside the root");
  // A symlink inside the root may not lead to a dotfile either.
  for (const auto& c : real.lexically_relative(base))
    if (!c.empty() && c.native()[0] == '.') return refuse(404, "dot components and dotfiles are not served");
  struct stat st {};
  if (::stat(real.c_str(), &st) != 0 || !S_ISREG(st.st_mode)) return refuse(404, "not a regular file");
  Resolved r;
  r.file = real;
  r.size = static_cast<std::uint64_t>(st.st_size);
  r.mtime_ns = static_cast<std::int64_t>(st.st_mtim.tv_sec) * 1'000'000'000 + st.st_mtim.tv_nsec;
  return r;
}

std::string contentTypeFor(const fs::path& file) {
  static const std::map<std::string, std::string> kTypes = {
      {".html", "text/html; charset=utf-8"}, {".htm", "text/html; charset=utf-8"},
      {".js", "text/javascript; charset=utf-8"}, {".mjs", "text/javascript; charset=utf-8"},
      {".css", "text/css; charset=utf-8"}, {".json", "application/json"},
      {".txt", "text/plain; charset=utf-8"}, {".log", "text/plain; charset=utf-8"},
      {".md", "text/markdown; charset=utf-8"}, {".csv", "text/csv; charset=utf-8"},
      {".svg", "image/svg+xml"}, {".png", "image/png"}, {".jpg", "image/jpeg"}, {".jpeg", "image/jpeg"},
      {".gif", "image/gif"}, {".webp", "image/webp"}, {".ico", "image/x-icon"},
      {".pgm", "image/x-portable-graymap"}, {".ppm", "image/x-portable-pixmap"},
      {".tif", "image/tiff"}, {".tiff", "image/tiff"}, {".exr", "image/x-exr"},
      {".ply", "application/x-ply"}, {".obj", "model/obj"}, {".glb", "model/gltf-binary"},
      {".gltf", "model/gltf+json"}, {".woff2", "font/woff2"}, {".woff", "font/woff"},
      {".wasm", "application/wasm"}, {".map", "application/json"}};
  std::string ext = file.extension().string();
  for (auto& c : ext) c = static_cast<char>(std::tolower(static_cast<unsigned char>(c)));
  auto it = kTypes.find(ext);
  return it == kTypes.end() ? "application/octet-stream" : it->second;
}

std::string etagFor(const Resolved& r, std::string_view variant) {
  char buf[96];
  std::snprintf(buf, sizeof buf, "\"%llx-%llx", static_cast<unsigned long long>(r.size),
                static_cast<unsigned long long>(r.mtime_ns));
  std::string tag = buf;
  if (!variant.empty()) tag += "-" + std::string(variant);
  return tag + "\"";
}

std::string httpDate(std::int64_t unix_ns) {
  const std::time_t t = static_cast<std::time_t>(unix_ns / 1'000'000'000);
  std::tm tm{};
  ::gmtime_r(&t, &tm);
  char buf[64];
  std::strftime(buf, sizeof buf, "%a, %d %b %Y %H:%M:%S GMT", &tm);
  return buf;
}

std::optional<std::int64_t> parseHttpDate(std::string_view text) {
  std::tm tm{};
  const std::string s(text);
  const char* end = ::strptime(s.c_str(), "%a, %d %b %Y %H:%M:%S GMT", &tm);
  if (!end || *end != '\0') return std::nullopt;
  return static_cast<std::int64_t>(::timegm(&tm));
}

std::optional<std::string> queryParam(std::string_view query, std::string_view name) {
  while (!query.empty()) {
    const std::size_t amp = query.find('&');
    const std::string_view pair = query.substr(0, amp);
    query.remove_prefix(amp == std::string_view::npos ? query.size() : amp + 1);
    const std::size_t eq = pair.find('=');
    if (pair.substr(0, eq) != name) continue;
    if (eq == std::string_view::npos) return std::string();
    std::string v(pair.substr(eq + 1));
    for (auto& c : v)
      if (c == '+') c = ' ';
    return percentDecode(v);
  }
  return std::nullopt;
}

std::optional<std::string> cookieValue(std::string_view header, std::string_view name) {
  while (!header.empty()) {
    const std::size_t semi = header.find(';');
    std::string_view pair = header.substr(0, semi);
    header.remove_prefix(semi == std::string_view::npos ? header.size() : semi + 1);
    while (!pair.empty() && pair.front() == ' ') pair.remove_prefix(1);
    const std::size_t eq = pair.find('=');
    if (eq == std::string_view::npos || pair.substr(0, eq) != name) continue;
    std::string_view v = pair.substr(eq + 1);
    if (v.size() >= 2 && v.front() == '"' && v.back() == '"') v = v.substr(1, v.size() - 2);
    return percentDecode(v);
  }
  return std::nullopt;
}

namespace {

// The maxval of a binary PGM's header, or 0 when it is not one.
int pgmMaxval(const fs::path& file) {
  std::ifstream in(file, std::ios::binary);
  std::string magic;
  int w = 0, h = 0, maxval = 0;
  in >> magic;
  if (magic != "P5") return 0;
  auto skip = [&] {
    for (;;) {
      in >> std::ws;
      if (in.peek() != '#') return;
      std::string comment;
      std::getline(in, comment);
    }
  };
  skip();
  in >> w;
  skip();
  in >> h;
  skip();
  in >> maxval;
  return in ? maxval : 0;
}

}  // namespace

Preview makePreview(const fs::path& file, std::string_view format, int size) {
  Preview out;
  cv::Mat img;
  try {
    img = cv::imread(file.string(), cv::IMREAD_ANYDEPTH | cv::IMREAD_ANYCOLOR);
  } catch (const cv::Exception& e) {
    out.error = "cannot read the image: " + std::string(e.what());
    return out;
  }
  if (img.empty()) {
    out.error = "not an image this daemon can preview";
    return out;
  }
  if (img.depth() != CV_8U) {
    double maxval = 65535.0;
    if (img.depth() == CV_16U) {
      if (const int m = pgmMaxval(file); m > 0) maxval = m;
    } else {
      double lo = 0, hi = 0;  // float maps (EXR): their own range
      cv::minMaxLoc(img.reshape(1), &lo, &hi);
      maxval = hi > 0 ? hi : 1.0;
    }
    cv::Mat eight;
    img.convertTo(eight, CV_8U, 255.0 / maxval);
    img = eight;
  }
  const int long_side = std::max(img.cols, img.rows);
  if (long_side > size) {
    const double f = static_cast<double>(size) / long_side;
    cv::Mat small;
    cv::resize(img, small, cv::Size(std::max(1, static_cast<int>(img.cols * f + 0.5)),
                                    std::max(1, static_cast<int>(img.rows * f + 0.5))),
               0, 0, cv::INTER_AREA);
    img = small;
  }
  std::vector<uchar> buf;
  std::vector<int> params;
  std::string ext = ".png";
  if (format == "jpeg") {
    ext = ".jpg";
    params = {cv::IMWRITE_JPEG_QUALITY, 85};
  }
  try {
    if (!cv::imencode(ext, img, buf, params)) {
      out.error = "cannot encode the preview";
      return out;
    }
  } catch (const cv::Exception& e) {
    out.error = "cannot encode the preview: " + std::string(e.what());
    return out;
  }
  out.bytes.assign(buf.begin(), buf.end());
  return out;
}

namespace {

struct PreviewCache {
  std::mutex mutex;
  std::list<std::string> order;  // most recent first
  std::map<std::string, std::pair<std::shared_future<Preview>, std::list<std::string>::iterator>> entries;
};

PreviewCache& previewCache() {
  static PreviewCache cache;
  return cache;
}

}  // namespace

Preview cachedPreview(const fs::path& file, const std::string& etag, std::string_view format, int size) {
  const std::string key = file.string() + "\n" + etag;  // the etag names the variant too
  PreviewCache& c = previewCache();
  std::promise<Preview> promise;
  std::shared_future<Preview> future;
  bool mine = false;
  {
    std::lock_guard lock(c.mutex);
    auto it = c.entries.find(key);
    if (it != c.entries.end()) {
      c.order.splice(c.order.begin(), c.order, it->second.second);
      future = it->second.first;
    } else {
      future = promise.get_future().share();
      c.order.push_front(key);
      c.entries.emplace(key, std::make_pair(future, c.order.begin()));
      while (c.entries.size() > kPreviewCacheEntries) {
        c.entries.erase(c.order.back());
        c.order.pop_back();
      }
      mine = true;
    }
  }
  if (mine) {
    Preview p = makePreview(file, format, size);
    if (p.bytes.empty()) {
      // Failures are not kept: the file may be complete on the next request.
      std::lock_guard lock(c.mutex);
      if (auto it = c.entries.find(key); it != c.entries.end()) {
        c.order.erase(it->second.second);
        c.entries.erase(it);
      }
    }
    promise.set_value(std::move(p));
  }
  return future.get();
}

int setThisThreadNice(int nice) {
  // Linux: a thread's nice value is per thread (its tid as the "process").
  return ::setpriority(PRIO_PROCESS, static_cast<id_t>(::syscall(SYS_gettid)), nice) == 0 ? 0 : errno;
}

void lowerThisThreadPriority() {
  thread_local bool lowered = false;
  if (lowered) return;
  lowered = true;
  setThisThreadNice(10);
}

}  // namespace polarig::protocol::detail
