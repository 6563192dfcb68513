#include "deploy/drivers/line_framing.h"

#include <stdexcept>

namespace wm::deploy {

LineFramer::LineFramer(size_t max_line) : max_line_(max_line) {
  if (max_line == 0) throw std::invalid_argument("LineFramer: max_line must be positive");
  // Room for a maximal line plus one recv() chunk, so the buffer normally never reallocates.
  buf_.reserve(max_line + 8192);
}

void LineFramer::append(std::string_view bytes) {
  // Compact before growing: the consumed prefix is dead weight once it dominates the buffer.
  if (start_ > 0 && (start_ == buf_.size() || start_ >= buf_.size() / 2)) {
    buf_.erase(0, start_);
    scan_ -= start_;
    start_ = 0;
  }
  buf_.append(bytes);
}

LineFramer::Result LineFramer::next(std::string& line) {
  for (;;) {
    size_t pos = buf_.find("\r\n", scan_);
    if (pos == std::string::npos) {
      // A trailing '\r' may be the first half of a terminator split across two recv() chunks.
      scan_ = buf_.size() > start_ && buf_.back() == '\r' ? buf_.size() - 1 : buf_.size();
      if (skipping_) {
        start_ = scan_;  // drop the over-long line's bytes as they come
        return Result::kNeedMore;
      }
      if (scan_ - start_ > max_line_) {  // the bytes before scan_ surely belong to this line
        line.assign(buf_, start_, kPreviewBytes);
        skipping_ = true;
        start_ = scan_;
        return Result::kTooLong;
      }
      return Result::kNeedMore;
    }
    const size_t len = pos - start_;
    const size_t begin = start_;
    start_ = scan_ = pos + 2;
    if (skipping_) {
      skipping_ = false;  // the over-long line ends here; resume with the next one
      continue;
    }
    if (len > max_line_) {
      line.assign(buf_, begin, kPreviewBytes);
      return Result::kTooLong;
    }
    line.assign(buf_, begin, len);
    return Result::kLine;
  }
}

void LineFramer::clear() {
  buf_.clear();
  start_ = scan_ = 0;
  skipping_ = false;
}

}  // namespace wm::deploy
