#pragma once
// Line framing for line-delimited JSON over a byte stream (the RealMan controller's TCP protocol): bytes
// go in as they arrive from recv(), complete "\r\n"-terminated lines come out. A line longer than the
// bound is reported once and then skipped up to its terminator, so a peer that never sends "\r\n" cannot
// grow the buffer without limit, and the stream resynchronises on the next line.
#include <cstddef>
#include <string>
#include <string_view>

namespace wm::deploy {

class LineFramer {
 public:
  enum class Result {
    kLine,      // `line` holds the next complete line, terminator removed
    kNeedMore,  // no complete line buffered
    kTooLong,   // a line exceeded max_line; `line` holds its beginning (at most preview_bytes)
  };
  static constexpr size_t kDefaultMaxLine = 64 * 1024;
  static constexpr size_t kPreviewBytes = 200;

  explicit LineFramer(size_t max_line = kDefaultMaxLine);

  void append(std::string_view bytes);
  // Takes the next line out of the buffer. `line` is reused so a steady stream does not allocate.
  Result next(std::string& line);
  // Forgets everything buffered (after a reconnection the old stream's partial line is meaningless).
  void clear();

  size_t buffered() const { return buf_.size() - start_; }
  size_t max_line() const { return max_line_; }

 private:
  std::string buf_;
  size_t start_ = 0;  // first unconsumed byte; consumed bytes are compacted away lazily
  size_t scan_ = 0;   // where the search for "\r\n" resumes (bytes before it hold no terminator)
  size_t max_line_;
  bool skipping_ = false;  // inside an over-long line: drop bytes up to its terminator
};

}  // namespace wm::deploy
