#include "deploy/drivers/realman_driver.h"

#include <netdb.h>
#include <netinet/in.h>
#include <netinet/tcp.h>
#include <poll.h>
#include <sys/socket.h>
#include <unistd.h>

#include <algorithm>
#include <cerrno>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <cstring>
#include <numbers>
#include <stdexcept>
#include <thread>

#include <nlohmann/json.hpp>

namespace wm::deploy {

namespace {

constexpr double kDeg = std::numbers::pi / 180.0;
constexpr double kRadToMilliDeg = 1000.0 / kDeg;

// The connection is gone (or unusable): the caller reconnects. Carries the bare reason.
struct ConnectionLost : std::runtime_error {
  using std::runtime_error::runtime_error;
};
// The controller said something the driver cannot use, or did not answer in time. The connection is
// kept: a late or malformed line does not mean the stream is broken. Carries the full message.
struct ProtocolError : std::runtime_error {
  using std::runtime_error::runtime_error;
};

std::string fmt(double v, const char* spec = "%.3f") {
  char buf[64];
  std::snprintf(buf, sizeof buf, spec, v);
  return buf;
}

// The offending text as it can be printed in a log line: truncated, control bytes escaped.
std::string quote(const std::string& text, size_t max_chars = 120) {
  std::string out = "\"";
  for (size_t i = 0; i < text.size() && i < max_chars; ++i) {
    unsigned char c = static_cast<unsigned char>(text[i]);
    if (c == '"' || c == '\\') {
      out += '\\';
      out += char(c);
    } else if (c < 0x20 || c == 0x7f) {
      char buf[8];
      std::snprintf(buf, sizeof buf, "\\x%02x", c);
      out += buf;
    } else {
      out += char(c);
    }
  }
  out += '"';
  if (text.size() > max_chars) out += "… (" + std::to_string(text.size()) + " bytes)";
  return out;
}

std::string errno_text(const char* call, int err) { return std::string(call) + ": " + std::strerror(err); }

int poll_ms(double seconds) { return int(std::clamp(std::ceil(seconds * 1000.0), 1.0, 1e9)); }

void validate(const RealManConfig& c) {
  auto positive = [](double v) { return std::isfinite(v) && v > 0; };
  if (c.host.empty()) throw std::invalid_argument("RealManConfig: host is empty");
  if (c.port < 1 || c.port > 65535) throw std::invalid_argument("RealManConfig: port must be in [1, 65535]");
  if (!positive(c.connect_timeout_s) || !positive(c.read_timeout_s))
    throw std::invalid_argument("RealManConfig: connect_timeout_s and read_timeout_s must be positive");
  if (!(c.min_period_s >= 0.02 && c.min_period_s <= 1.0))
    throw std::invalid_argument(
        "RealManConfig: min_period_s must be in [0.02, 1] (the controller needs >= 20 ms)");
  if (!(c.max_step_deg > 0 && c.max_step_deg <= 10.0))
    throw std::invalid_argument(
        "RealManConfig: max_step_deg must be in (0, 10] (the controller refuses > 10°)");
  if (c.reconnect_attempts < 0) throw std::invalid_argument("RealManConfig: reconnect_attempts must be >= 0");
  if (!(c.reconnect_delay_s >= 0 && std::isfinite(c.reconnect_delay_s)))
    throw std::invalid_argument("RealManConfig: reconnect_delay_s must be >= 0");
}

}  // namespace

RealManConfig parse_realman_config(ConfigReader& r) {
  RealManConfig c;
  c.host = r.string("host", c.host);
  if (c.host.empty()) r.fail("host", "must not be empty");
  c.port = int(r.integer_in("port", 1, 65535, c.port));
  c.connect_timeout_s = r.number_in("connect_timeout_s", 0.01, 60.0, c.connect_timeout_s);
  c.read_timeout_s = r.number_in("read_timeout_s", 0.01, 60.0, c.read_timeout_s);
  c.min_period_s = r.number_in("min_period_s", 0.02, 1.0, c.min_period_s);
  c.max_step_deg = r.number_in("max_step_deg", 0.001, 10.0, c.max_step_deg);
  c.reconnect_attempts = int(r.integer_in("reconnect_attempts", 0, 100, c.reconnect_attempts));
  c.reconnect_delay_s = r.number_in("reconnect_delay_s", 0.0, 10.0, c.reconnect_delay_s);
  r.finish();
  return c;
}

std::array<int, kJoints> RealManRobot::to_millidegrees(const JointVector& q) {
  std::array<int, kJoints> out;
  for (int i = 0; i < kJoints; ++i) out[i] = int(std::llround(q[i] * kRadToMilliDeg));
  return out;
}

RealManRobot::RealManRobot(const RealManConfig& cfg)
    : cfg_(cfg), name_("RealMan " + cfg.host + ":" + std::to_string(cfg.port)), limits_(rm75_limits()) {
  validate(cfg_);
  tx_.reserve(256);
  line_.reserve(1024);
  try {
    connect_once();
  } catch (const ConnectionLost& e) {
    throw std::runtime_error(name_ + ": cannot connect (" + e.what() + ")");
  }
}

RealManRobot::~RealManRobot() { disconnect(); }

double RealManRobot::now() const {
  return std::chrono::duration<double>(std::chrono::steady_clock::now().time_since_epoch()).count();
}

void RealManRobot::disconnect() {
  if (fd_ >= 0) ::close(fd_);
  fd_ = -1;
}

void RealManRobot::connect_once() {
  disconnect();
  addrinfo hints{};
  hints.ai_family = AF_INET;
  hints.ai_socktype = SOCK_STREAM;
  addrinfo* res = nullptr;
  const std::string port = std::to_string(cfg_.port);
  if (int rc = ::getaddrinfo(cfg_.host.c_str(), port.c_str(), &hints, &res); rc != 0)
    throw ConnectionLost("cannot resolve host: " + std::string(::gai_strerror(rc)));
  // Only the first IPv4 address: the controller has one, and trying several would multiply the timeout.
  sockaddr_storage addr{};
  const socklen_t addr_len = res->ai_addrlen;
  std::memcpy(&addr, res->ai_addr, addr_len);
  ::freeaddrinfo(res);

  int fd = ::socket(AF_INET, SOCK_STREAM | SOCK_NONBLOCK | SOCK_CLOEXEC, 0);
  if (fd < 0) throw ConnectionLost(errno_text("socket", errno));
  // Targets are small and time-critical: Nagle would hold one back until the previous is acknowledged.
  int one = 1;
  ::setsockopt(fd, IPPROTO_TCP, TCP_NODELAY, &one, sizeof one);
  if (::connect(fd, reinterpret_cast<const sockaddr*>(&addr), addr_len) != 0) {
    if (errno != EINPROGRESS) {
      int err = errno;
      ::close(fd);
      throw ConnectionLost(errno_text("connect", err));
    }
    const double deadline = now() + cfg_.connect_timeout_s;
    for (;;) {
      pollfd p{fd, POLLOUT, 0};
      int rc = ::poll(&p, 1, poll_ms(deadline - now()));
      if (rc > 0) break;
      if (rc < 0 && errno == EINTR) continue;
      int err = errno;
      ::close(fd);
      if (rc == 0 || now() >= deadline)
        throw ConnectionLost("connect timed out after " + fmt(cfg_.connect_timeout_s, "%g") + " s");
      throw ConnectionLost(errno_text("poll", err));
    }
    int err = 0;
    socklen_t len = sizeof err;
    if (::getsockopt(fd, SOL_SOCKET, SO_ERROR, &err, &len) != 0) err = errno;
    if (err != 0) {
      ::close(fd);
      throw ConnectionLost(errno_text("connect", err));
    }
  }
  fd_ = fd;
  framer_.clear();  // a partial line of the previous connection is meaningless on this one
}

void RealManRobot::reconnect(const std::string& reason) {
  disconnect();
  std::string last;
  for (int i = 0; i < cfg_.reconnect_attempts; ++i) {
    if (i > 0) std::this_thread::sleep_for(std::chrono::duration<double>(cfg_.reconnect_delay_s));
    try {
      connect_once();
      return;
    } catch (const ConnectionLost& e) {
      last = e.what();
    }
  }
  if (cfg_.reconnect_attempts == 0)
    throw std::runtime_error(name_ + ": connection lost (" + reason + "), reconnection disabled");
  throw std::runtime_error(name_ + ": connection lost (" + reason + "), " +
                           std::to_string(cfg_.reconnect_attempts) +
                           " reconnection attempts failed (last: " + last + ")");
}

template <class Op>
void RealManRobot::with_connection(Op&& op) {
  if (fd_ >= 0) {
    try {
      drain();
      op();
      return;
    } catch (const ConnectionLost& e) {
      drop_reason_ = e.what();
    }
  }
  // A call after an unsuccessful reconnection names the original drop, not just "not connected".
  reconnect(drop_reason_);
  try {
    op();
  } catch (const ConnectionLost& e) {
    // Bounded: one reconnection round per call, so a controller that accepts and hangs up at once
    // cannot keep the caller here.
    disconnect();
    drop_reason_ = e.what();
    throw std::runtime_error(name_ + ": connection lost again right after reconnecting (" + e.what() + ")");
  }
}

void RealManRobot::drain() {
  // Bounded so a controller streaming pushes faster than we read cannot keep us here.
  for (int i = 0; i < 64; ++i) {
    ssize_t n = ::recv(fd_, rx_.data(), rx_.size(), MSG_DONTWAIT);
    if (n > 0) {
      framer_.append(std::string_view(rx_.data(), size_t(n)));
      while (framer_.next(line_) != LineFramer::Result::kNeedMore) {
      }
      continue;
    }
    if (n == 0) throw ConnectionLost("controller closed the connection");
    if (errno == EINTR) continue;
    if (errno == EAGAIN || errno == EWOULDBLOCK) return;
    throw ConnectionLost(errno_text("recv", errno));
  }
}

void RealManRobot::send_line(const std::string& line) {
  const double deadline = now() + cfg_.read_timeout_s;
  size_t off = 0;
  while (off < line.size()) {
    // MSG_NOSIGNAL: a peer that went away must give EPIPE here, not kill the process with SIGPIPE.
    ssize_t n = ::send(fd_, line.data() + off, line.size() - off, MSG_NOSIGNAL | MSG_DONTWAIT);
    if (n > 0) {
      off += size_t(n);
      continue;
    }
    if (n < 0 && errno == EINTR) continue;
    if (n < 0 && errno != EAGAIN && errno != EWOULDBLOCK) throw ConnectionLost(errno_text("send", errno));
    const double left = deadline - now();
    // Half a line may be out: the stream cannot be trusted any more, so this counts as a lost connection.
    if (left <= 0) throw ConnectionLost("send blocked for " + fmt(cfg_.read_timeout_s, "%g") + " s");
    pollfd p{fd_, POLLOUT, 0};
    if (::poll(&p, 1, poll_ms(left)) < 0 && errno != EINTR) throw ConnectionLost(errno_text("poll", errno));
  }
}

template <class Accept>
void RealManRobot::await_reply(const char* what, Accept&& accept) {
  const double deadline = now() + cfg_.read_timeout_s;
  int skipped = 0;
  for (;;) {
    for (;;) {
      const LineFramer::Result r = framer_.next(line_);
      if (r == LineFramer::Result::kNeedMore) break;
      if (r == LineFramer::Result::kTooLong)
        throw ProtocolError(name_ + ": reply line longer than " + std::to_string(framer_.max_line()) +
                            " bytes without \\r\\n, starting " + quote(line_));
      const nlohmann::json j = nlohmann::json::parse(line_, nullptr, false);
      if (j.is_discarded()) throw ProtocolError(name_ + ": reply is not JSON: " + quote(line_));
      if (!j.is_object()) throw ProtocolError(name_ + ": reply is not a JSON object: " + quote(line_));
      if (accept(j)) return;
      ++skipped;  // unsolicited: canfd acknowledgements, pushes, replies to earlier commands
    }
    const double left = deadline - now();
    if (left <= 0)
      throw ProtocolError(name_ + ": no " + what + " reply within " + fmt(cfg_.read_timeout_s, "%g") + " s" +
                          (skipped ? " (skipped " + std::to_string(skipped) + " other messages)" : ""));
    pollfd p{fd_, POLLIN, 0};
    int rc = ::poll(&p, 1, poll_ms(left));
    if (rc < 0) {
      if (errno == EINTR) continue;
      throw ConnectionLost(errno_text("poll", errno));
    }
    if (rc == 0) continue;
    ssize_t n = ::recv(fd_, rx_.data(), rx_.size(), MSG_DONTWAIT);
    if (n > 0) {
      framer_.append(std::string_view(rx_.data(), size_t(n)));
    } else if (n == 0) {
      throw ConnectionLost("controller closed the connection");
    } else if (errno != EINTR && errno != EAGAIN && errno != EWOULDBLOCK) {
      throw ConnectionLost(errno_text("recv", errno));
    }
  }
}

RealManRobot::Reading RealManRobot::request_state() {
  tx_ = "{\"command\":\"get_current_arm_state\"}\r\n";
  send_line(tx_);
  Reading out{};
  await_reply("current_arm_state", [&](const nlohmann::json& j) {
    auto st = j.find("state");
    if (st == j.end() || !st->is_string() || st->get_ref<const std::string&>() != "current_arm_state")
      return false;
    out.stamp = now();
    auto bad = [&](const std::string& problem) {
      return ProtocolError(name_ + ": malformed current_arm_state reply (" + problem + "): " + quote(line_));
    };
    auto as = j.find("arm_state");
    if (as == j.end() || !as->is_object()) throw bad("'arm_state' missing or not an object");
    auto joint = as->find("joint");
    if (joint == as->end() || !joint->is_array()) throw bad("'arm_state.joint' missing or not an array");
    if (joint->size() != size_t(kJoints))
      throw bad("expected " + std::to_string(kJoints) + " joints, got " + std::to_string(joint->size()));
    for (int i = 0; i < kJoints; ++i) {
      const nlohmann::json& v = (*joint)[size_t(i)];
      if (!v.is_number()) throw bad("joint " + std::to_string(i + 1) + " is not a number");
      out.q[i] = v.get<double>() / kRadToMilliDeg;
    }
    // Required, not defaulted: a reply without its error codes cannot vouch for a healthy arm.
    auto code = [&](const char* key) {
      auto e = as->find(key);
      if (e == as->end() || !e->is_number_integer())
        throw bad(std::string("'arm_state.") + key + "' missing or not an integer");
      return e->get<long long>();
    };
    out.arm_err = code("arm_err");
    out.sys_err = code("sys_err");
    return true;
  });
  return out;
}

void RealManRobot::send_target_now(const JointVector& q) {
  const std::array<int, kJoints> md = to_millidegrees(q);
  tx_ = "{\"command\":\"movej_canfd\",\"joint\":[";
  for (int i = 0; i < kJoints; ++i) {
    if (i) tx_ += ',';
    tx_ += std::to_string(md[i]);
  }
  tx_ += "],\"follow\":false}\r\n";
  send_line(tx_);
  // canfd targets are not acknowledged reliably; waiting for a reply would stall the loop.
  last_sent_ = q;
  last_sent_stamp_ = now();
  pending_.reset();
}

void RealManRobot::flush_pending_if_due() {
  if (pending_ && now() - last_sent_stamp_ >= cfg_.min_period_s) send_target_now(*pending_);
}

RobotState RealManRobot::read_state() {
  RobotState s;
  try {
    Reading r{};
    with_connection([&] {
      flush_pending_if_due();
      r = request_state();
    });
    s.stamp = r.stamp;
    s.q = r.q;
    if (prev_reading_ && r.stamp - prev_reading_->stamp > 1e-6) {
      const double dt = r.stamp - prev_reading_->stamp;
      for (int i = 0; i < kJoints; ++i) s.dq[i] = (r.q[i] - prev_reading_->q[i]) / dt;
    }
    prev_reading_ = r;
    last_q_ = r.q;
    if (r.arm_err != 0 || r.sys_err != 0) {
      char codes[96];
      std::snprintf(codes, sizeof codes, "arm_err=%lld (0x%llx), sys_err=%lld (0x%llx)", r.arm_err,
                    static_cast<unsigned long long>(r.arm_err), r.sys_err,
                    static_cast<unsigned long long>(r.sys_err));
      s.ok = false;
      s.error = name_ + ": controller reports an error: " + codes;
    }
  } catch (const std::exception& e) {
    s.ok = false;
    s.error = e.what();
    s.stamp = now();
    s.q = last_q_;
    s.dq.fill(0);
  }
  last_error_ = s.error;
  return s;
}

void RealManRobot::send_joint_targets(const JointVector& q) {
  last_error_.clear();
  try {
    for (int i = 0; i < kJoints; ++i)
      if (!std::isfinite(q[i]))
        throw std::invalid_argument(name_ + ": joint " + std::to_string(i + 1) + " target is not finite (" +
                                    fmt(q[i], "%g") + "); nothing sent");
    for (int i = 0; i < kJoints; ++i)
      if (q[i] < limits_.lower[i] || q[i] > limits_.upper[i])
        throw std::invalid_argument(name_ + ": joint " + std::to_string(i + 1) + " target " +
                                    fmt(q[i] / kDeg) + "° outside its limits [" +
                                    fmt(limits_.lower[i] / kDeg) + "°, " + fmt(limits_.upper[i] / kDeg) +
                                    "°]; nothing sent");
    JointVector ref;
    const char* ref_name = "the previous target";
    if (last_sent_) {
      ref = *last_sent_;
    } else {
      // Nothing sent since construction or stop(): the step is judged from where the arm is now.
      Reading r{};
      with_connection([&] { r = request_state(); });
      prev_reading_ = r;
      ref = last_q_ = r.q;
      ref_name = "the measured position";
    }
    for (int i = 0; i < kJoints; ++i)
      if (std::abs(q[i] - ref[i]) > cfg_.max_step_deg * kDeg)
        throw std::invalid_argument(name_ + ": joint " + std::to_string(i + 1) + " target jumps " +
                                    fmt(std::abs(q[i] - ref[i]) / kDeg) + "° from " + ref_name +
                                    " (max_step_deg " + fmt(cfg_.max_step_deg, "%g") + "); nothing sent");
    if (last_sent_ && now() - last_sent_stamp_ < cfg_.min_period_s) {
      pending_ = q;  // newest target wins; flushed by the next call after the period
      return;
    }
    with_connection([&] { send_target_now(q); });
  } catch (const std::exception& e) {
    last_error_ = e.what();
    throw;
  }
}

void RealManRobot::stop() {
  // A remembered target must never go out after a stop, and the next target is judged from the arm.
  pending_.reset();
  last_sent_.reset();
  last_error_.clear();
  try {
    std::string lost;
    for (int attempt = 0; attempt < 2; ++attempt) {  // the current connection, then one reconnection
      try {
        if (fd_ < 0) connect_once();
        drain();
        tx_ = "{\"command\":\"set_arm_stop\"}\r\n";
        send_line(tx_);
        bool stopped = false;
        await_reply("set_arm_stop", [&](const nlohmann::json& j) {
          auto it = j.find("arm_stop");
          if (it == j.end()) return false;
          if (!it->is_boolean())
            throw ProtocolError(
                name_ + ": malformed set_arm_stop reply ('arm_stop' is not a boolean): " + quote(line_));
          stopped = it->get<bool>();
          return true;
        });
        if (!stopped) last_error_ = name_ + ": the controller refused set_arm_stop (\"arm_stop\": false)";
        return;
      } catch (const ConnectionLost& e) {
        disconnect();
        lost = drop_reason_ = e.what();
      }
    }
    last_error_ = name_ + ": set_arm_stop not delivered: connection lost (" + lost + "), reconnecting failed";
  } catch (const ProtocolError& e) {
    last_error_ = e.what();  // already names host:port
  } catch (const std::exception& e) {
    last_error_ = name_ + ": set_arm_stop failed: " + e.what();
  } catch (...) {
    last_error_ = name_ + ": set_arm_stop failed";
  }
}

}  // namespace wm::deploy
