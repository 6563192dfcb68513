#include "train/baseline_methods.h"

#include <cmath>
#include <fstream>
#include <iterator>
#include <optional>
#include <stdexcept>

#include "core/config.h"
#include "core/fnv1a.h"
#include "deploy/baselines/point_ibvs.h"
#include "deploy/baselines/tag_features.h"
#include "deploy/runtime/eye_to_hand.h"
#include "train/vsnet_estimator.h"

namespace wm::train {

namespace {

using deploy::CameraVelocityStep;
using deploy::ControlUpdate;
using deploy::Frame;
using deploy::JointVector;

constexpr double kDegToRad = 3.14159265358979323846 / 180.0;

std::string read_text(const std::string& path) {
  std::ifstream in(path, std::ios::binary);
  if (!in) throw std::runtime_error(path + ": cannot read");
  return std::string(std::istreambuf_iterator<char>(in), std::istreambuf_iterator<char>());
}

// What every baseline controller forwards to: the inner controller that references the members below.
class ForwardingController : public deploy::VisualController {
 public:
  const char* name() const override { return inner_->name(); }
  bool needs_depth() const override { return inner_->needs_depth(); }
  void start(double t) override { inner_->start(t); }
  const ControlUpdate& update(const Frame& frame, const JointVector& q, double t) override {
    return inner_->update(frame, q, t);
  }

 protected:
  std::unique_ptr<deploy::VisualController> inner_;
};

// Moment-VS and 4-point IBVS: the baselines' own tag detector (ViSP) on each RGB frame, then the law. Reads
// Frame::rgb only, and of it only the tag's corners and PnP pose (Table I's tag geometry).
template <class Law>
class TagLawController final : public ForwardingController {
 public:
  template <class MakeLaw>
  TagLawController(const std::string& name, const BaselineConfig& cfg, const deploy::SceneConfig& scene,
                   const deploy::RM75Kinematics& kinematics, const cv::Mat& goal_rgb, MakeLaw make_law)
      : kin_(kinematics),
        mapping_(kin_, scene.camera_pose(), cfg.damping),
        detector_(scene.intrinsics, scene.tag_size) {
    const std::optional<deploy::TagObservation> goal = detector_.detect(goal_rgb);
    if (!goal) throw std::runtime_error(name + ": its tag detector finds no tag in the goal image");
    law_.emplace(make_law(*goal));
    inner_ = std::make_unique<deploy::ImageLawController>(
        name,
        [this](const Frame& frame) {
          const std::optional<deploy::TagObservation> obs = detector_.detect(frame.rgb);
          if (!obs) {
            CameraVelocityStep none;
            none.why = "no tag detected";
            return none;
          }
          return law_->step(*obs);
        },
        mapping_, cfg.bounds);
  }

 private:
  deploy::RM75Kinematics kin_;
  deploy::EyeToHandMapping mapping_;
  deploy::BaselineTagDetector detector_;
  std::optional<Law> law_;
};

// ViT-VS-E2H: dense descriptors of Frame::rgb matched to the goal's, depth from Frame::depth (an RGB-D
// camera).
class DenseLawController final : public ForwardingController {
 public:
  DenseLawController(const BaselineConfig& cfg, const deploy::SceneConfig& scene,
                     const deploy::RM75Kinematics& kinematics, const cv::Mat& goal_rgb,
                     const cv::Mat& goal_depth)
      : kin_(kinematics), mapping_(kin_, scene.camera_pose(), cfg.damping) {
    deploy::DenseCorrespondenceVsOptions opt = cfg.dense;
    opt.gain = cfg.lambda;
    law_ = std::make_unique<deploy::DenseCorrespondenceVs>(cfg.backbone, scene.intrinsics, goal_rgb, opt,
                                                           goal_depth);
    inner_ = std::make_unique<deploy::ImageLawController>(
        "ViT-VS-E2H", [this](const Frame& frame) { return law_->step(frame.rgb, frame.depth); }, mapping_,
        cfg.bounds, /*needs_depth=*/true);
  }

 private:
  deploy::RM75Kinematics kin_;
  deploy::EyeToHandMapping mapping_;
  std::unique_ptr<deploy::DenseCorrespondenceVs> law_;
};

// VSNet-E2H: the network's relative-pose estimate from Frame::rgb and the goal image.
class VsnetPoseEstimator final : public deploy::RelativePoseEstimator {
 public:
  VsnetPoseEstimator(const std::string& weights, const cv::Mat& goal_rgb)
      : estimator_(VsnetEstimator::load(weights)) {
    estimator_.set_goal(goal_rgb);
  }
  std::optional<deploy::Pose> estimate(const Frame& frame) override { return estimator_.predict(frame.rgb); }
  const VsnetEstimator& estimator() const { return estimator_; }

 private:
  VsnetEstimator estimator_;
};

class VsnetController final : public ForwardingController {
 public:
  VsnetController(const BaselineConfig& cfg, const deploy::SceneConfig& scene, const cv::Mat& goal_rgb)
      : estimator_(cfg.weights, goal_rgb),
        // The tool frame of the network's labels, as its weights file records it.
        kin_(estimator_.estimator().info().flange_T_tool),
        mapping_(kin_, scene.camera_pose(), cfg.damping) {
    deploy::RelativePoseControlConfig pose = cfg.pose;
    pose.bounds = cfg.bounds;
    inner_ = std::make_unique<deploy::RelativePoseController>("VSNet-E2H", estimator_, mapping_, pose);
  }

 private:
  VsnetPoseEstimator estimator_;
  deploy::RM75Kinematics kin_;
  deploy::EyeToHandMapping mapping_;
};

class BaselineMethod final : public TrialMethod {
 public:
  explicit BaselineMethod(BaselineConfig cfg) : cfg_(std::move(cfg)) {
    // What ran, in a line: the method and a digest of its settings (the whole config is in report.json);
    // for vsnet also a digest of the weights file, which must load before any trial runs.
    Fnv1a64 config;
    const std::string text = cfg_.json.dump();
    config.add(text.data(), text.size());
    identity_ = cfg_.method + " config fnv1a64:" + config.hex();
    if (cfg_.method == "vsnet") {
      const VsnetEstimator e = VsnetEstimator::load(cfg_.weights);
      Fnv1a64 weights;
      const std::string bytes = read_text(cfg_.weights);
      weights.add(bytes.data(), bytes.size());
      identity_ += ", weights fnv1a64:" + weights.hex();
    }
  }
  std::string identity() const override { return identity_; }
  TrialSetup prepare(deploy::SimRig& rig, const TrialPair& pair, const TrialsConfig& cfg) const override {
    TrialSetup s;
    cv::Mat goal_depth;
    if (cfg_.method == "vit-vs") {
      // ViT-VS-E2H's RGB-D camera takes the goal image with its depth; the same render as every method's
      // goal.
      rig.sim_robot().reset(pair.goal);
      const deploy::RenderOutput goal = rig.render_now(pair.goal_seed);
      s.goal_rgb = goal.rgb;
      goal_depth = goal.depth;
    } else {
      s.goal_rgb = render_trial_goal(rig, pair);
    }
    s.controller = make_baseline_controller(cfg_, cfg.rig.scene, rig.kinematics(), s.goal_rgb, goal_depth);
    return s;
  }

 private:
  BaselineConfig cfg_;
  std::string identity_;
};

}  // namespace

std::string baseline_display_name(const std::string& method) {
  if (method == "moment-vs") return "Moment-VS";
  if (method == "ibvs") return "IBVS (4 points)";
  if (method == "vit-vs") return "ViT-VS-E2H";
  if (method == "vsnet") return "VSNet-E2H";
  throw std::invalid_argument("unknown baseline method '" + method + "'");
}

BaselineConfig parse_baseline_config(const std::string& text, const std::string& where) {
  ConfigReader r = ConfigReader::from_string(text, where);
  BaselineConfig c;
  c.method = r.choice("method", {"moment-vs", "ibvs", "vit-vs", "vsnet"});
  c.description = r.string("description", "");
  c.lambda = r.number_in("lambda", 1e-6, 100, c.lambda);
  c.damping = r.number_in("damping", 0, 10, c.damping);
  ConfigReader b = r.child("bounds", true);
  c.bounds.max_linear_m_s = b.number_in("max_linear_m_s", 1e-6, 10, c.bounds.max_linear_m_s);
  c.bounds.max_angular_rad_s = b.number_in("max_angular_rad_s", 1e-6, 10, c.bounds.max_angular_rad_s);
  b.finish();
  auto only_for = [&](const char* key, const char* method) {
    if (r.has(key) && c.method != method)
      r.fail(key,
             std::string("only a \"") + method + "\" baseline takes it (this one is \"" + c.method + "\")");
  };
  only_for("moment_vs", "moment-vs");
  only_for("vit_vs", "vit-vs");
  only_for("vsnet", "vsnet");
  ConfigReader m = r.child("moment_vs", true);
  const std::string inv = m.choice("invariants", {"sx_sy", "px_py"}, "sx_sy");
  c.invariants = inv == "sx_sy" ? deploy::MomentInvariants::kSxSy : deploy::MomentInvariants::kPxPy;
  m.finish();
  ConfigReader v = r.child("vit_vs", true);
  if (v.has("backbone")) {
    ConfigReader bb = v.child("backbone");
    c.backbone = deploy::parse_backbone_config(bb);
    bb.finish();
  }
  deploy::DenseCorrespondenceVsOptions& d = c.dense;
  d.min_similarity = v.number_in("min_similarity", -1, 1, d.min_similarity);
  d.max_correspondences = int(v.integer_in("max_correspondences", 0, 1024, d.max_correspondences));
  d.min_correspondences = int(v.integer_in("min_correspondences", 3, 1024, d.min_correspondences));
  d.subcell = v.boolean("subcell", d.subcell);
  d.min_depth = v.number_in("min_depth", 0, 100, d.min_depth);
  d.max_depth = v.number_in("max_depth", 0, 100, d.max_depth);
  if (d.max_depth <= d.min_depth) v.fail("max_depth", "must exceed min_depth");
  d.min_depth_coverage = v.number_in("min_depth_coverage", 0, 1, d.min_depth_coverage);
  d.robust_iterations = int(v.integer_in("robust_iterations", 0, 100, d.robust_iterations));
  const std::string robust = v.choice("robust_weight", {"huber", "tukey"}, "huber");
  d.robust_weight = robust == "huber" ? deploy::DenseCorrespondenceVsOptions::RobustWeight::kHuber
                                      : deploy::DenseCorrespondenceVsOptions::RobustWeight::kTukey;
  d.huber_k = v.number_in("huber_k", 1e-3, 100, d.huber_k);
  d.tukey_c = v.number_in("tukey_c", 1e-3, 100, d.tukey_c);
  v.finish();
  ConfigReader n = r.child("vsnet", true);
  c.weights = n.string("weights", "");
  c.pose.gain = n.number_in("gain", 1e-6, 100, c.pose.gain);
  c.pose.max_step_m = n.number_in("max_step_m", 1e-6, 10, c.pose.max_step_m);
  c.pose.max_step_rad = n.number_in("max_step_deg", 1e-3, 180, c.pose.max_step_rad / kDegToRad) * kDegToRad;
  n.finish();
  r.finish();
  c.json = nlohmann::json::parse(text);
  return c;
}

BaselineConfig load_baseline_config(const std::string& path) {
  return parse_baseline_config(read_text(path), path);
}

std::unique_ptr<deploy::VisualController> make_baseline_controller(const BaselineConfig& cfg,
                                                                   const deploy::SceneConfig& scene,
                                                                   const deploy::RM75Kinematics& kinematics,
                                                                   const cv::Mat& goal_rgb,
                                                                   const cv::Mat& goal_depth) {
  if (cfg.method == "moment-vs") {
    return std::make_unique<TagLawController<deploy::MomentVs>>(
        baseline_display_name(cfg.method), cfg, scene, kinematics, goal_rgb,
        [&](const deploy::TagObservation& goal) {
          return deploy::MomentVs(scene.intrinsics, goal, cfg.lambda, cfg.invariants);
        });
  }
  if (cfg.method == "ibvs") {
    return std::make_unique<TagLawController<deploy::PointIbvs>>(
        baseline_display_name(cfg.method), cfg, scene, kinematics, goal_rgb,
        [&](const deploy::TagObservation& goal) {
          return deploy::PointIbvs(scene.intrinsics, goal, cfg.lambda);
        });
  }
  if (cfg.method == "vit-vs")
    return std::make_unique<DenseLawController>(cfg, scene, kinematics, goal_rgb, goal_depth);
  if (cfg.method == "vsnet") {
    if (cfg.weights.empty())
      throw std::invalid_argument("vsnet baseline: no weights (the config's vsnet.weights or --weights)");
    return std::make_unique<VsnetController>(cfg, scene, goal_rgb);
  }
  throw std::invalid_argument("unknown baseline method '" + cfg.method + "'");
}

std::unique_ptr<TrialMethod> make_baseline_method(const BaselineConfig& cfg) {
  if (cfg.method == "vsnet" && cfg.weights.empty())
    throw std::invalid_argument("vsnet baseline: no weights (the config's vsnet.weights or --weights)");
  return std::make_unique<BaselineMethod>(cfg);
}

}  // namespace wm::train
