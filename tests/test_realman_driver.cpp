// The RealMan driver against a fake controller on loopback: what goes on the wire, what comes back, and
// how the driver behaves when the controller misbehaves or disappears.
#include <arpa/inet.h>
#include <netinet/in.h>
#include <poll.h>
#include <sys/socket.h>
#include <unistd.h>

#include <atomic>
#include <chrono>
#include <cmath>
#include <condition_variable>
#include <functional>
#include <mutex>
#include <numbers>
#include <optional>
#include <string>
#include <thread>
#include <vector>

#include <gmock/gmock.h>
#include <gtest/gtest.h>

#include "core/config.h"
#include "deploy/drivers/line_framing.h"
#include "deploy/drivers/realman_driver.h"

namespace wm::deploy {
namespace {

using ::testing::HasSubstr;
constexpr double kDeg = std::numbers::pi / 180.0;
const std::string kDrop = "<<drop the connection>>";  // a handler's reply that hangs up instead

double seconds_since(std::chrono::steady_clock::time_point t0) {
  return std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
}
void sleep_s(double s) { std::this_thread::sleep_for(std::chrono::duration<double>(s)); }

// A RealMan controller on 127.0.0.1: one client at a time, every received line recorded, replies from
// a handler (or the defaults: the arm state it holds, set_arm_stop confirmed, nothing for movej_canfd).
class FakeController {
 public:
  // Returns the raw bytes to answer `line` with, or nullopt for the default answer. Runs on the fake's
  // thread with its lock held: it must not call the fake's methods.
  using Handler = std::function<std::optional<std::string>(const std::string& line)>;

  FakeController() {
    listen_fd_ = ::socket(AF_INET, SOCK_STREAM | SOCK_CLOEXEC, 0);
    sockaddr_in a{};
    a.sin_family = AF_INET;
    a.sin_addr.s_addr = htonl(INADDR_LOOPBACK);
    a.sin_port = 0;
    if (::bind(listen_fd_, reinterpret_cast<sockaddr*>(&a), sizeof a) != 0 || ::listen(listen_fd_, 4) != 0)
      throw std::runtime_error("fake controller: bind/listen failed");
    socklen_t len = sizeof a;
    ::getsockname(listen_fd_, reinterpret_cast<sockaddr*>(&a), &len);
    port_ = ntohs(a.sin_port);
    thread_ = std::thread([this] { run(); });
  }
  ~FakeController() {
    stop_ = true;
    thread_.join();
    if (client_ >= 0) ::close(client_);
    ::close(listen_fd_);
  }

  int port() const { return port_; }
  int accepts() const { return accepts_; }
  void set_handler(Handler h) {
    std::lock_guard lock(mu_);
    handler_ = std::move(h);
  }
  void set_joints(std::array<long long, kJoints> j, long long arm_err = 0, long long sys_err = 0) {
    std::lock_guard lock(mu_);
    joints_ = j;
    arm_err_ = arm_err;
    sys_err_ = sys_err;
  }
  std::vector<std::string> lines() const {
    std::lock_guard lock(mu_);
    return lines_;
  }
  std::string raw() const {
    std::lock_guard lock(mu_);
    return raw_;
  }
  int count(const std::string& needle) const {
    std::lock_guard lock(mu_);
    int n = 0;
    for (const auto& l : lines_) n += l.find(needle) != std::string::npos;
    return n;
  }
  // Hangs up on the current client and returns once the socket is closed.
  void drop_client() {
    std::unique_lock lock(mu_);
    drop_ = true;
    cv_.wait(lock, [&] { return !drop_; });
  }
  // Sends bytes to the current client now, unasked.
  void push(const std::string& bytes) {
    std::unique_lock lock(mu_);
    push_ = bytes;
    cv_.wait(lock, [&] { return push_.empty(); });
  }
  // Waits (bounded) until `needle` has been received `n` times.
  bool wait_for(const std::string& needle, int n, double timeout_s = 1.0) const {
    auto t0 = std::chrono::steady_clock::now();
    while (count(needle) < n) {
      if (seconds_since(t0) > timeout_s) return false;
      sleep_s(0.002);
    }
    return true;
  }

  static std::string state_line(const std::vector<long long>& joints, long long arm_err = 0,
                                long long sys_err = 0) {
    std::string s = R"({"state":"current_arm_state","arm_state":{"joint":[)";
    for (size_t i = 0; i < joints.size(); ++i) {
      if (i) s += ',';
      s += std::to_string(joints[i]);
    }
    s += R"(],"pose":[0,0,0,0,0,0],"arm_err":)" + std::to_string(arm_err) +
         ",\"sys_err\":" + std::to_string(sys_err) + "}}\r\n";
    return s;
  }

 private:
  std::string default_reply(const std::string& line) {
    if (line.find("get_current_arm_state") != std::string::npos)
      return state_line({joints_.begin(), joints_.end()}, arm_err_, sys_err_);
    if (line.find("set_arm_stop") != std::string::npos)
      return "{\"command\":\"set_arm_stop\",\"arm_stop\":true}\r\n";
    return "";
  }
  void close_client() {
    if (client_ >= 0) ::close(client_);
    client_ = -1;
  }
  void send_all(const std::string& bytes) {
    size_t off = 0;
    while (client_ >= 0 && off < bytes.size()) {
      ssize_t n = ::send(client_, bytes.data() + off, bytes.size() - off, MSG_NOSIGNAL);
      if (n <= 0) return close_client();
      off += size_t(n);
    }
  }
  void run() {
    char buf[4096];
    std::string line;
    while (!stop_) {
      pollfd fds[2] = {{listen_fd_, POLLIN, 0}, {client_, POLLIN, 0}};
      ::poll(fds, client_ >= 0 ? 2 : 1, 5);
      std::lock_guard lock(mu_);
      if (drop_) {
        close_client();
        drop_ = false;
        cv_.notify_all();
        continue;
      }
      if (!push_.empty()) {
        send_all(push_);
        push_.clear();
        cv_.notify_all();
      }
      if (client_ >= 0 && (fds[1].revents & (POLLIN | POLLHUP | POLLERR))) {
        ssize_t n = ::recv(client_, buf, sizeof buf, 0);
        if (n <= 0) {
          close_client();
        } else {
          raw_.append(buf, size_t(n));
          framer_.append(std::string_view(buf, size_t(n)));
          while (client_ >= 0 && framer_.next(line) == LineFramer::Result::kLine) {
            lines_.push_back(line);
            std::optional<std::string> reply = handler_ ? handler_(line) : std::nullopt;
            std::string bytes = reply ? *reply : default_reply(line);
            if (bytes == kDrop)
              close_client();
            else
              send_all(bytes);
          }
        }
      }
      if (fds[0].revents & POLLIN) {
        int c = ::accept4(listen_fd_, nullptr, nullptr, SOCK_CLOEXEC);
        if (c >= 0) {
          close_client();
          client_ = c;
          framer_.clear();
          ++accepts_;
        }
      }
    }
  }

  int listen_fd_ = -1, client_ = -1, port_ = 0;
  std::atomic<bool> stop_{false};
  std::atomic<int> accepts_{0};
  std::thread thread_;
  mutable std::mutex mu_;
  std::condition_variable cv_;
  bool drop_ = false;
  std::string push_;
  Handler handler_;
  std::array<long long, kJoints> joints_{};
  long long arm_err_ = 0, sys_err_ = 0;
  std::vector<std::string> lines_;
  std::string raw_;
  LineFramer framer_;
};

RealManConfig test_config(int port) {
  RealManConfig c;
  c.host = "127.0.0.1";
  c.port = port;
  c.connect_timeout_s = 0.5;
  c.read_timeout_s = 0.3;
  c.min_period_s = 0.034;
  c.reconnect_attempts = 3;
  c.reconnect_delay_s = 0.05;
  return c;
}

// A port with nothing listening on it (bound, then released).
int free_port() {
  int fd = ::socket(AF_INET, SOCK_STREAM, 0);
  sockaddr_in a{};
  a.sin_family = AF_INET;
  a.sin_addr.s_addr = htonl(INADDR_LOOPBACK);
  ::bind(fd, reinterpret_cast<sockaddr*>(&a), sizeof a);
  socklen_t len = sizeof a;
  ::getsockname(fd, reinterpret_cast<sockaddr*>(&a), &len);
  ::close(fd);
  return ntohs(a.sin_port);
}

std::string where(int port) { return "RealMan 127.0.0.1:" + std::to_string(port); }

TEST(LineFramer, SplitsOnCrLfAcrossChunksAndSkipsOverlongLines) {
  LineFramer f(16);
  std::string line;
  f.append("ab\r");
  EXPECT_EQ(f.next(line), LineFramer::Result::kNeedMore);
  f.append("\ncd\r\nef");
  ASSERT_EQ(f.next(line), LineFramer::Result::kLine);
  EXPECT_EQ(line, "ab");
  ASSERT_EQ(f.next(line), LineFramer::Result::kLine);
  EXPECT_EQ(line, "cd");
  EXPECT_EQ(f.next(line), LineFramer::Result::kNeedMore);
  f.append("\n\r\n");  // a bare "\n" is part of the line, not a terminator
  ASSERT_EQ(f.next(line), LineFramer::Result::kLine);
  EXPECT_EQ(line, "ef\n");
  // 16 bytes is the bound: an exactly-16-byte line passes, 17 without a terminator is reported once.
  f.append("0123456789abcdef\r\n");
  ASSERT_EQ(f.next(line), LineFramer::Result::kLine);
  EXPECT_EQ(line.size(), 16u);
  f.append("0123456789abcdefX");
  ASSERT_EQ(f.next(line), LineFramer::Result::kTooLong);
  EXPECT_EQ(line.substr(0, 4), "0123");
  f.append(std::string(100, 'y'));
  EXPECT_EQ(f.next(line), LineFramer::Result::kNeedMore);
  EXPECT_LT(f.buffered(), 2u);  // the over-long line is dropped as it arrives, not buffered
  f.append("yyy\r\nok\r\n");
  ASSERT_EQ(f.next(line), LineFramer::Result::kLine);
  EXPECT_EQ(line, "ok");
}

// (1) framing and units of a streamed target.
TEST(RealManDriver, TargetGoesOutAsMovejCanfdInMillidegrees) {
  FakeController fake;
  fake.set_joints({0, 0, 10000, 0, 0, 0, 0});  // every target joint within 10° of the arm
  RealManRobot robot(test_config(fake.port()));
  const JointVector q = {0.1, -0.15, 12.3456 * kDeg, -7.0001 * kDeg, 0.0, 0.0001, -0.17};
  const std::array<int, kJoints> expected = {5730, -8594, 12346, -7000, 0, 6, -9740};
  EXPECT_EQ(RealManRobot::to_millidegrees(q), expected);
  robot.send_joint_targets(q);
  ASSERT_TRUE(fake.wait_for("movej_canfd", 1));
  const std::string line =
      R"({"command":"movej_canfd","joint":[5730,-8594,12346,-7000,0,6,-9740],"follow":false})";
  EXPECT_THAT(fake.raw(), HasSubstr(line + "\r\n"));
  // Nothing sent yet, so the driver first read where the arm is (the step check's reference).
  std::vector<std::string> lines = fake.lines();
  ASSERT_EQ(lines.size(), 2u);
  EXPECT_EQ(lines[0], R"({"command":"get_current_arm_state"})");
  EXPECT_EQ(lines[1], line);
  EXPECT_TRUE(robot.last_error().empty());
}

// (2) state in rad, dq by finite difference.
TEST(RealManDriver, ReadStateConvertsMillidegreesAndDifferencesVelocity) {
  FakeController fake;
  fake.set_joints({10000, -20000, 30500, 0, 45000, -90000, 180001});
  RealManRobot robot(test_config(fake.port()));
  RobotState s1 = robot.read_state();
  ASSERT_TRUE(s1.ok) << s1.error;
  const double want[kJoints] = {10.0, -20.0, 30.5, 0.0, 45.0, -90.0, 180.001};
  for (int i = 0; i < kJoints; ++i) EXPECT_NEAR(s1.q[i], want[i] * kDeg, 1e-12) << i;
  for (double v : s1.dq) EXPECT_EQ(v, 0.0);  // no earlier reading
  sleep_s(0.05);
  fake.set_joints({11000, -20000, 30000, 0, 45000, -90000, 180001});
  RobotState s2 = robot.read_state();
  ASSERT_TRUE(s2.ok) << s2.error;
  const double dt = s2.stamp - s1.stamp;
  EXPECT_GT(dt, 0.045);
  EXPECT_LT(dt, 1.0);
  EXPECT_NEAR(s2.dq[0], 1.0 * kDeg / dt, 1e-9);
  EXPECT_NEAR(s2.dq[2], -0.5 * kDeg / dt, 1e-9);
  for (int i : {1, 3, 4, 5, 6}) EXPECT_EQ(s2.dq[i], 0.0);
}

// (3) controller-reported errors.
TEST(RealManDriver, ArmOrSystemErrorCodesMakeTheStateNotOk) {
  FakeController fake;
  fake.set_joints({1000, 0, 0, 0, 0, 0, 0}, 4097, 0);
  RealManRobot robot(test_config(fake.port()));
  RobotState s = robot.read_state();
  EXPECT_FALSE(s.ok);
  EXPECT_THAT(s.error, HasSubstr(where(fake.port())));
  EXPECT_THAT(s.error, HasSubstr("arm_err=4097"));
  EXPECT_THAT(s.error, HasSubstr("sys_err=0"));
  EXPECT_NEAR(s.q[0], 1.0 * kDeg, 1e-12);  // the position itself was measured
  fake.set_joints({}, 0, 12);
  s = robot.read_state();
  EXPECT_FALSE(s.ok);
  EXPECT_THAT(s.error, HasSubstr("sys_err=12"));
  fake.set_joints({});
  EXPECT_TRUE(robot.read_state().ok);
}

// (4) malformed replies are errors naming the problem, and the driver keeps working.
TEST(RealManDriver, MalformedRepliesAreReportedAndTheDriverRecovers) {
  FakeController fake;
  fake.set_joints({5000, 0, 0, 0, 0, 0, 0});
  std::atomic<int> mode{0};
  fake.set_handler([&](const std::string& line) -> std::optional<std::string> {
    if (line.find("get_current_arm_state") == std::string::npos) return std::nullopt;
    switch (mode.exchange(0)) {
      case 1:
        return std::string("this is not json\r\n");
      case 2:
        return FakeController::state_line({1, 2, 3, 4, 5, 6});
      case 3:
        return std::string(
                   R"({"state":"current_arm_state","arm_state":{"joint":["a",0,0,0,0,0,0],"arm_err":0,"sys_err":0}})") +
               "\r\n";
      case 4:
        return std::string(R"({"state":"current_arm_state","arm_state":{"joint":[0,0,0,0,0,0,0]}})") + "\r\n";
      case 5:
        return std::string(70 * 1024, 'x') + "\r\n";
      default:
        return std::nullopt;
    }
  });
  RealManRobot robot(test_config(fake.port()));
  const std::pair<int, std::vector<std::string>> cases[] = {
      {1, {"not JSON", "\"this is not json\""}}, {2, {"expected 7 joints, got 6", "[1,2,3,4,5,6]"}},
      {3, {"joint 1 is not a number"}},          {4, {"'arm_state.arm_err' missing"}},
      {5, {"longer than 65536 bytes", "xxxx"}},
  };
  for (const auto& [m, needles] : cases) {
    mode = m;
    RobotState bad = robot.read_state();
    EXPECT_FALSE(bad.ok) << m;
    EXPECT_THAT(bad.error, HasSubstr(where(fake.port()))) << m;
    for (const auto& n : needles) EXPECT_THAT(bad.error, HasSubstr(n)) << m;
    EXPECT_LT(bad.error.size(), 600u) << "the offending text is truncated";
    EXPECT_EQ(robot.last_error(), bad.error);
    RobotState good = robot.read_state();
    ASSERT_TRUE(good.ok) << m << ": " << good.error;
    EXPECT_NEAR(good.q[0], 5.0 * kDeg, 1e-12);
  }
  EXPECT_EQ(fake.accepts(), 1);  // recovered on the same connection
}

// (5) a dropped connection is re-established; a vanished controller is an error in bounded time.
TEST(RealManDriver, ReconnectsAfterADropAndFailsBoundedWhenTheControllerIsGone) {
  auto fake = std::make_unique<FakeController>();
  const int port = fake->port();
  RealManRobot robot(test_config(port));
  ASSERT_TRUE(robot.read_state().ok);
  fake->drop_client();
  RobotState s = robot.read_state();
  EXPECT_TRUE(s.ok) << s.error;
  EXPECT_EQ(fake->accepts(), 2);

  // The controller hangs up on the request itself: the driver reconnects and asks again.
  std::atomic<bool> hang_up{true};
  fake->set_handler([&](const std::string& line) -> std::optional<std::string> {
    if (line.find("get_current_arm_state") != std::string::npos && hang_up.exchange(false)) return kDrop;
    return std::nullopt;
  });
  s = robot.read_state();
  EXPECT_TRUE(s.ok) << s.error;
  EXPECT_EQ(fake->accepts(), 3);

  robot.send_joint_targets({});
  ASSERT_TRUE(fake->wait_for("movej_canfd", 1));  // received before the hang-up, not lost in it
  fake->drop_client();
  sleep_s(0.05);
  robot.send_joint_targets({0.01, 0, 0, 0, 0, 0, 0});
  ASSERT_TRUE(fake->wait_for("movej_canfd", 2));
  EXPECT_EQ(fake->accepts(), 4);

  fake.reset();  // the controller is gone: nothing listens any more
  auto t0 = std::chrono::steady_clock::now();
  s = robot.read_state();
  const double took = seconds_since(t0);
  EXPECT_FALSE(s.ok);
  EXPECT_THAT(s.error, HasSubstr(where(port) + ": connection lost ("));
  EXPECT_THAT(s.error, HasSubstr("3 reconnection attempts failed"));
  EXPECT_GE(took, 2 * 0.05 - 0.01);  // the delay between attempts was honoured
  EXPECT_LT(took, 1.5);
  EXPECT_FALSE(robot.connected());
  sleep_s(0.05);
  try {
    robot.send_joint_targets({0.02, 0, 0, 0, 0, 0, 0});
    ADD_FAILURE() << "send_joint_targets did not throw";
  } catch (const std::runtime_error& e) {
    EXPECT_THAT(e.what(), HasSubstr(where(port) + ": connection lost (controller closed the connection)"));
    EXPECT_THAT(e.what(), HasSubstr("3 reconnection attempts failed"));
  }
}

// (6) nothing listening, and a controller that never completes the handshake.
TEST(RealManDriver, ConnectFailuresAreClearAndBounded) {
  const int port = free_port();
  auto t0 = std::chrono::steady_clock::now();
  try {
    RealManRobot robot(test_config(port));
    ADD_FAILURE() << "constructor did not throw";
  } catch (const std::runtime_error& e) {
    EXPECT_THAT(e.what(), HasSubstr(where(port) + ": cannot connect (connect: Connection refused)"));
  }
  EXPECT_LT(seconds_since(t0), 0.5);

  // A listener whose accept queue is full drops further SYNs, so connect() neither succeeds nor fails.
  int lfd = ::socket(AF_INET, SOCK_STREAM, 0);
  sockaddr_in a{};
  a.sin_family = AF_INET;
  a.sin_addr.s_addr = htonl(INADDR_LOOPBACK);
  ASSERT_EQ(::bind(lfd, reinterpret_cast<sockaddr*>(&a), sizeof a), 0);
  ASSERT_EQ(::listen(lfd, 0), 0);
  socklen_t len = sizeof a;
  ::getsockname(lfd, reinterpret_cast<sockaddr*>(&a), &len);
  std::vector<int> fillers;
  for (int i = 0; i < 3; ++i) {
    int c = ::socket(AF_INET, SOCK_STREAM | SOCK_NONBLOCK, 0);
    ::connect(c, reinterpret_cast<sockaddr*>(&a), sizeof a);
    fillers.push_back(c);
  }
  sleep_s(0.05);
  RealManConfig cfg = test_config(ntohs(a.sin_port));
  cfg.connect_timeout_s = 0.2;
  t0 = std::chrono::steady_clock::now();
  try {
    RealManRobot robot(cfg);
    ADD_FAILURE() << "constructor did not throw";
  } catch (const std::runtime_error& e) {
    EXPECT_THAT(e.what(), HasSubstr(where(cfg.port) + ": cannot connect (connect timed out after 0.2 s)"));
  }
  const double took = seconds_since(t0);
  EXPECT_GE(took, 0.19);
  EXPECT_LT(took, 0.6);
  for (int c : fillers) ::close(c);
  ::close(lfd);
}

// (7) unsafe targets are refused before anything is sent.
TEST(RealManDriver, UnsafeTargetsAreRefusedAndNothingIsSent) {
  FakeController fake;
  fake.set_joints({0, 125000, 0, 0, 0, 0, 0});  // joint 2 near its 130° limit
  RealManConfig cfg = test_config(fake.port());
  cfg.max_step_deg = 5;
  RealManRobot robot(cfg);
  auto refused = [&](const JointVector& q, const std::string& needle) {
    try {
      robot.send_joint_targets(q);
      ADD_FAILURE() << "not refused: " << needle;
    } catch (const std::invalid_argument& e) {
      EXPECT_THAT(e.what(), HasSubstr(needle));
      EXPECT_THAT(e.what(), HasSubstr(where(fake.port())));
      EXPECT_EQ(robot.last_error(), e.what());
    }
  };
  JointVector q = {0, 125 * kDeg, 0, 0, 0, 0, 0};
  // The first step is measured from the arm's position: 6° > 5°.
  JointVector far = q;
  far[0] = 6 * kDeg;
  refused(far, "joint 1 target jumps 6.000° from the measured position (max_step_deg 5)");
  JointVector outside = q;
  outside[1] = 130.5 * kDeg;  // also 5.5° from the arm, but the limit is what it must say
  refused(outside, "joint 2 target 130.500° outside its limits [-130.000°, 130.000°]");
  JointVector nan = q;
  nan[3] = std::nan("");
  refused(nan, "joint 4 target is not finite");
  JointVector inf = q;
  inf[6] = -INFINITY;
  refused(inf, "joint 7 target is not finite");
  ASSERT_TRUE(robot.read_state().ok);  // a round trip: everything sent before it has arrived
  EXPECT_EQ(fake.count("movej_canfd"), 0);

  q[2] = 4 * kDeg;
  robot.send_joint_targets(q);  // 4° from the measured position: fine
  sleep_s(0.05);
  JointVector jump = q;
  jump[2] = -1.5 * kDeg;  // 5.5° from the previous target, though only 1.5° from the arm
  refused(jump, "joint 3 target jumps 5.500° from the previous target");
  ASSERT_TRUE(robot.read_state().ok);
  EXPECT_EQ(fake.count("movej_canfd"), 1);
}

// (8) rate limit: a target within min_period_s of the last sent one is remembered, newest wins, and
// goes out with the next call once the period has passed.
TEST(RealManDriver, TargetsWithinTheMinimumPeriodAreDeferredNewestWins) {
  FakeController fake;
  RealManConfig cfg = test_config(fake.port());
  cfg.min_period_s = 0.15;
  RealManRobot robot(cfg);
  auto target = [](double deg) { return JointVector{deg * kDeg, 0, 0, 0, 0, 0, 0}; };
  auto last_movej = [&] {
    std::vector<std::string> lines = fake.lines();
    for (auto it = lines.rbegin(); it != lines.rend(); ++it)
      if (it->find("movej_canfd") != std::string::npos) return *it;
    return std::string();
  };
  auto t0 = std::chrono::steady_clock::now();
  robot.send_joint_targets(target(1));  // A: sent
  robot.send_joint_targets(target(2));  // B: deferred
  robot.send_joint_targets(target(3));  // C: deferred, replaces B
  ASSERT_TRUE(robot.read_state().ok);   // within the period: flushes nothing, and is a round trip
  ASSERT_LT(seconds_since(t0), cfg.min_period_s) << "machine too slow for this timing test";
  EXPECT_EQ(fake.count("movej_canfd"), 1);
  EXPECT_THAT(last_movej(), HasSubstr("[1000,0,"));

  sleep_s(0.2);
  ASSERT_TRUE(robot.read_state().ok);  // the period has passed: C goes out before the state request
  EXPECT_EQ(fake.count("movej_canfd"), 2);
  EXPECT_THAT(last_movej(), HasSubstr("[3000,0,"));
  std::vector<std::string> lines = fake.lines();
  ASSERT_GE(lines.size(), 2u);
  EXPECT_THAT(lines[lines.size() - 2], HasSubstr("[3000,0,"));
  EXPECT_THAT(lines.back(), HasSubstr("get_current_arm_state"));

  robot.send_joint_targets(target(4));  // D: deferred (C just went out)
  sleep_s(0.2);
  robot.send_joint_targets(target(5));  // E: the period has passed, E itself goes out, D is dropped
  ASSERT_TRUE(robot.read_state().ok);
  EXPECT_EQ(fake.count("movej_canfd"), 3);
  EXPECT_EQ(fake.count("[4000,0,"), 0);
  EXPECT_THAT(last_movej(), HasSubstr("[5000,0,"));

  // stop() discards a remembered target.
  robot.send_joint_targets(target(6));
  robot.stop();
  sleep_s(0.2);
  ASSERT_TRUE(robot.read_state().ok);
  EXPECT_EQ(fake.count("movej_canfd"), 3);
}

// (9) stop().
TEST(RealManDriver, StopSendsSetArmStopAndReportsFailuresWithoutThrowing) {
  auto fake = std::make_unique<FakeController>();
  const int port = fake->port();
  RealManRobot robot(test_config(port));
  robot.stop();
  EXPECT_TRUE(robot.last_error().empty()) << robot.last_error();
  EXPECT_EQ(fake->lines(), std::vector<std::string>{R"({"command":"set_arm_stop"})"});
  EXPECT_THAT(fake->raw(), HasSubstr("{\"command\":\"set_arm_stop\"}\r\n"));

  // The controller refuses.
  fake->set_handler([](const std::string& line) -> std::optional<std::string> {
    if (line.find("set_arm_stop") != std::string::npos)
      return std::string("{\"command\":\"set_arm_stop\",\"arm_stop\":false}\r\n");
    return std::nullopt;
  });
  robot.stop();
  EXPECT_THAT(robot.last_error(), HasSubstr("arm_stop\": false"));
  fake->set_handler(nullptr);

  // After the connection dropped, stop() reconnects and still gets through.
  fake->drop_client();
  robot.stop();
  EXPECT_TRUE(robot.last_error().empty()) << robot.last_error();
  EXPECT_EQ(fake->count("set_arm_stop"), 3);
  EXPECT_EQ(fake->accepts(), 2);

  // No confirmation: reported after the read timeout.
  fake->set_handler([](const std::string&) -> std::optional<std::string> { return std::string(); });
  robot.stop();
  EXPECT_THAT(robot.last_error(), HasSubstr(where(port) + ": no set_arm_stop reply within 0.3 s"));
  EXPECT_EQ(fake->count("set_arm_stop"), 4);

  // The controller is gone: no exception, an error, bounded time (no reconnection delays in stop()).
  fake.reset();
  auto t0 = std::chrono::steady_clock::now();
  EXPECT_NO_THROW(robot.stop());
  EXPECT_LT(seconds_since(t0), 0.5);
  EXPECT_THAT(robot.last_error(), HasSubstr(where(port) + ": set_arm_stop not delivered"));
}

// (10) unsolicited lines are skipped; a reply that never comes is an error after read_timeout_s.
TEST(RealManDriver, UnsolicitedLinesAreSkippedAndAMissingReplyTimesOut) {
  FakeController fake;
  fake.set_joints({0, 0, 7000, 0, 0, 0, 0});
  std::atomic<int> mode{0};
  fake.set_handler([&](const std::string& line) -> std::optional<std::string> {
    if (line.find("get_current_arm_state") == std::string::npos) return std::nullopt;
    if (mode == 1)  // chatter, a stale-looking reply to another command, then the answer
      return std::string("{\"command\":\"movej_canfd\",\"trajectory_state\":true}\r\n") +
             "{\"state\":\"joint_position_push\",\"joint\":[1,2,3,4,5,6,7]}\r\n" +
             "{\"command\":\"set_arm_stop\",\"arm_stop\":true}\r\n" +
             FakeController::state_line({0, 0, 8000, 0, 0, 0, 0});
    if (mode == 2) return std::string("{\"state\":\"other\"}\r\n");  // never the state reply
    return std::nullopt;
  });
  RealManConfig cfg = test_config(fake.port());
  cfg.read_timeout_s = 0.2;
  RealManRobot robot(cfg);
  mode = 1;
  RobotState s = robot.read_state();
  ASSERT_TRUE(s.ok) << s.error;
  EXPECT_NEAR(s.q[2], 8 * kDeg, 1e-12);

  // Pushed between requests: drained and discarded before the next request.
  mode = 0;
  fake.push(FakeController::state_line({0, 0, 99000, 0, 0, 0, 0}) + "{\"garbage\r\n");
  sleep_s(0.02);
  s = robot.read_state();
  ASSERT_TRUE(s.ok) << s.error;
  EXPECT_NEAR(s.q[2], 7 * kDeg, 1e-12);

  mode = 2;
  auto t0 = std::chrono::steady_clock::now();
  s = robot.read_state();
  const double took = seconds_since(t0);
  EXPECT_FALSE(s.ok);
  EXPECT_THAT(s.error, HasSubstr(where(fake.port()) +
                                 ": no current_arm_state reply within 0.2 s (skipped 1 other messages)"));
  EXPECT_NEAR(s.q[2], 7 * kDeg, 1e-12) << "q stays the last measured position";
  EXPECT_GE(took, 0.19);
  EXPECT_LT(took, 0.5);
  mode = 0;
  EXPECT_TRUE(robot.read_state().ok);
}

// (11) strict configuration.
TEST(RealManDriver, ConfigIsStrict) {
  ConfigReader r = ConfigReader::from_string(
      R"({"host": "10.0.0.2", "port": 9000, "read_timeout_s": 0.25, "max_step_deg": 5, "reconnect_attempts": 1})",
      "robot.json");
  RealManConfig c = parse_realman_config(r);
  EXPECT_EQ(c.host, "10.0.0.2");
  EXPECT_EQ(c.port, 9000);
  EXPECT_EQ(c.read_timeout_s, 0.25);
  EXPECT_EQ(c.max_step_deg, 5);
  EXPECT_EQ(c.reconnect_attempts, 1);
  EXPECT_EQ(c.connect_timeout_s, RealManConfig{}.connect_timeout_s);
  EXPECT_EQ(c.min_period_s, 0.034);

  auto error_of = [](const std::string& text) {
    try {
      ConfigReader r = ConfigReader::from_string(text, "robot.json");
      parse_realman_config(r);
    } catch (const ConfigError& e) {
      return std::string(e.what());
    }
    return std::string("no error");
  };
  EXPECT_THAT(error_of(R"({"host": "10.0.0.2", "read_timeout": 1})"), HasSubstr("read_timeout"));
  EXPECT_THAT(error_of(R"({"port": 70000})"), HasSubstr("port"));
  EXPECT_THAT(error_of(R"({"min_period_s": 0.01})"), HasSubstr("min_period_s"));
  EXPECT_THAT(error_of(R"({"max_step_deg": 12})"), HasSubstr("max_step_deg"));
  EXPECT_THAT(error_of(R"({"host": ""})"), HasSubstr("host"));

  RealManConfig bad;
  bad.min_period_s = 0.001;
  EXPECT_THROW({ RealManRobot robot(bad); }, std::invalid_argument);  // code-built configs are checked too
}

}  // namespace
}  // namespace wm::deploy
