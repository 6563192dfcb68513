#pragma once
// The RealMan RM75 arm behind the Robot interface, over the controller's JSON/TCP protocol: one JSON
// object per line, each terminated by "\r\n", joint angles as integers in units of 0.001°.
//
//   target:  {"command":"movej_canfd","joint":[7 ints],"follow":false}   (no reply is awaited)
//   state:   {"command":"get_current_arm_state"}  ->
//            {"state":"current_arm_state","arm_state":{"joint":[7 ints],"pose":[…],"arm_err":0,"sys_err":0}}
//   stop:    {"command":"set_arm_stop"}  -> {"command":"set_arm_stop","arm_stop":true}
//
// Behaviour a caller relies on:
// - Construction connects once (connect_timeout_s) and throws std::runtime_error naming host:port when
//   nothing answers: an arm that is not there at start-up is a set-up error, not something to retry.
// - read_state() never throws. Any failure gives ok = false with `error` naming host:port; q then holds
//   the last position that was measured (zeros before the first) and dq is zero. A nonzero arm_err or
//   sys_err gives ok = false with both codes in `error`, but q is the measured position.
// - stamp is the driver's std::chrono::steady_clock at the moment the reply line was complete (seconds
//   since the clock's epoch), not the controller's clock: the protocol carries no timestamp.
// - dq is a finite difference of the last two successful readings over their stamps (zero on the first
//   reading). It is as noisy as the 0.001° quantisation over the reading interval, and it averages over
//   that interval, so read at the control rate rather than occasionally.
// - send_joint_targets(q) throws std::invalid_argument, and sends nothing, for a non-finite target, a
//   target outside rm75_limits(), or a step of more than max_step_deg on any joint from the previous
//   target that was sent. With no previous target (after construction or stop()) the step is measured
//   from a fresh reading of the arm, so resuming after stop() starts from where the arm actually is.
// - Rate limit, "newest target wins": the controller needs at least ~20 ms between canfd targets. A
//   target given less than min_period_s after the last one that was sent is validated, then remembered
//   instead of sent (replacing any target remembered before). The remembered target goes out with the
//   next send_joint_targets() or read_state() call made once the period has passed, so a control loop
//   that reads the state every cycle never leaves its latest target unsent for more than one cycle.
//   A loop running exactly at 1 / min_period_s will see about every other target deferred; run it a
//   little slower than the limit.
// - A dropped connection (EOF, ECONNRESET, EPIPE, any socket error) is noticed before each command by
//   draining what the controller sent (its unsolicited lines are discarded; they would otherwise fill
//   the socket buffer and could be mistaken for a later reply). The driver then reconnects, up to
//   reconnect_attempts times with reconnect_delay_s between tries, and repeats the command once
//   connected. When every attempt fails, read_state() gives ok = false and send_joint_targets() throws
//   std::runtime_error, both saying "RealMan HOST:PORT: connection lost (…), N reconnection attempts
//   failed". The next call tries again.
// - While waiting for the state reply, lines that are JSON objects but not "current_arm_state" are
//   skipped; no reply within read_timeout_s is an error (the connection is kept). A reply that is not
//   JSON, has fields of the wrong type, the wrong joint count, or a line longer than 64 KiB without
//   "\r\n" is an error quoting the (truncated) text; the stream resynchronises on the next line.
// - stop() never throws. It drops any remembered target, sends set_arm_stop even after earlier errors
//   (reconnecting once, without delay, if the connection is gone) and waits up to read_timeout_s for the
//   confirmation. A failure, or "arm_stop": false, is reported by last_error().
// - Not thread-safe: one control thread owns the driver.
#include <array>
#include <optional>
#include <string>

#include "core/config.h"
#include "deploy/drivers/line_framing.h"
#include "deploy/rm75_kinematics.h"
#include "deploy/robot.h"

namespace wm::deploy {

struct RealManConfig {
  std::string host = "192.168.1.18";  // numeric IPv4 or a name in /etc/hosts (lookup is not timed)
  int port = 8080;
  double connect_timeout_s = 2.0;
  double read_timeout_s = 0.5;  // also bounds a blocked send
  double min_period_s = 0.034;  // between two sent targets; the controller needs >= 20 ms
  double max_step_deg = 10.0;   // per joint between two sent targets; the controller refuses > 10°
  int reconnect_attempts = 3;
  double reconnect_delay_s = 0.5;
};

// Reads {"host", "port", "connect_timeout_s", "read_timeout_s", "min_period_s", "max_step_deg",
// "reconnect_attempts", "reconnect_delay_s"}, all optional, and finishes the reader: it must be the
// driver's own object, and any other key in it is a ConfigError.
RealManConfig parse_realman_config(ConfigReader& reader);

class RealManRobot final : public Robot {
 public:
  explicit RealManRobot(const RealManConfig& cfg);
  ~RealManRobot() override;
  RealManRobot(const RealManRobot&) = delete;
  RealManRobot& operator=(const RealManRobot&) = delete;

  RobotState read_state() override;
  void send_joint_targets(const JointVector& q) override;
  void stop() override;

  // The error of the most recent call, empty when it succeeded (stop() reports only here).
  const std::string& last_error() const { return last_error_; }
  bool connected() const { return fd_ >= 0; }
  // "RealMan HOST:PORT", the prefix of every error message.
  const std::string& name() const { return name_; }

  // The wire form of a target, exposed for tests: rad -> 0.001° rounded to nearest.
  static std::array<int, kJoints> to_millidegrees(const JointVector& q);

 private:
  struct Reading {
    double stamp;
    JointVector q;
    long long arm_err, sys_err;
  };
  void connect_once();  // throws ConnectionLost
  void disconnect();
  void reconnect(const std::string& reason);  // up to reconnect_attempts; throws std::runtime_error
  // Runs `op` with a live connection, reconnecting and repeating it when the connection drops.
  template <class Op>
  void with_connection(Op&& op);
  void drain();  // reads what is pending without waiting; throws ConnectionLost on EOF
  void send_line(const std::string& line);
  // Waits for a line that `accept` takes (returns true for), skipping other JSON objects; throws on a
  // timeout or a malformed line. `what` names the awaited reply in errors.
  template <class Accept>
  void await_reply(const char* what, Accept&& accept);
  Reading request_state();
  void send_target_now(const JointVector& q);
  void flush_pending_if_due();
  double now() const;

  RealManConfig cfg_;
  std::string name_;
  JointLimits limits_;
  int fd_ = -1;
  LineFramer framer_;
  std::array<char, 8192> rx_{};
  std::string line_, tx_;
  std::string last_error_;
  std::string drop_reason_ = "not connected";  // why the connection went, for later errors

  std::optional<JointVector> last_sent_, pending_;
  double last_sent_stamp_ = 0;
  std::optional<Reading> prev_reading_;
  JointVector last_q_{};
};

}  // namespace wm::deploy
