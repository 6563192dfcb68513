#pragma once
// A small random-weight runtime model whose input is the runtime perception's (33 × 32² adapter input from
// the default oriented-gradient backbone's channel map), written with train::write_model_file. Shared by the
// runtime and trial tests: they need the runtime to run (and to compare against the training modules), not
// to servo well. Input statistics are set away from the identity so that a runtime ignoring them fails.
#include <memory>
#include <string>

#include "core/autograd.h"
#include "deploy/perception/perception_config.h"
#include "train/export.h"

namespace wm::testing {

// Writes a runtime model file of these weights with a random channel map for the oriented-gradient
// backbone (`orientation_weight` 0: the backbone's default), σ = (0.2, 0.2, 0.1, 0.3) and the default
// tracker: what the runtime's perception needs besides the weights.
inline void write_random_perception_model(const std::string& path, const nn::WorldModel& wm,
                                          const nn::Policy& policy, double orientation_weight, Rng& rng) {
  deploy::BackboneConfig bc;
  if (orientation_weight > 0) bc.orientation_weight = orientation_weight;
  const auto backbone = deploy::make_backbone(bc);
  deploy::ChannelMap map;
  map.dim = backbone->dim();
  for (int i = 0; i < map.dim; ++i) map.mean.push_back(float(0.01 * rng.normal()));
  for (int i = 0; i < deploy::kAdapterChannels * map.dim; ++i)
    map.components.push_back(float(0.1 * rng.normal()));
  map.variance.assign(size_t(deploy::kAdapterChannels), 1.0);
  deploy::ModelInfo info;
  info.world_model = wm.cfg;
  info.policy = policy.cfg;
  info.sigma = {0.2, 0.2, 0.1, 0.3};
  info.backbone = backbone->identity();
  nlohmann::json backbone_json = {{"type", "oriented_gradients"}};
  if (orientation_weight > 0) backbone_json["orientation_weight"] = orientation_weight;
  info.perception = {{"backbone", backbone_json},
                     {"tracker", nlohmann::json::object()},
                     {"segmenter", {{"type", "simulator_mask"}}}};
  train::write_model_file(path, wm, policy, map, info);
}

struct RuntimeModelFixture {
  nn::WorldModelConfig wm_cfg;
  nn::PolicyConfig pol_cfg;
  std::unique_ptr<nn::WorldModel> wm;
  std::unique_ptr<nn::Policy> policy;
  std::string path;

  explicit RuntimeModelFixture(std::string file) : path(std::move(file)) {
    wm_cfg.latent = 16, wm_cfg.layers = 2, wm_cfg.heads = 2, wm_cfg.ff = 24, wm_cfg.history = 4;
    wm_cfg.adapter_widths = {8, 16, 16}, wm_cfg.groups = 4, wm_cfg.dynamics_hidden = 20;
    wm_cfg.error_hidden = 12, wm_cfg.normalize_proprio = true;
    pol_cfg.latent = 16, pol_cfg.layers = 2, pol_cfg.heads = 2, pol_cfg.ff = 20, pol_cfg.history = 4;
    pol_cfg.normalize_proprio = true;
    wm = std::make_unique<nn::WorldModel>(wm_cfg, uint64_t(1));
    policy = std::make_unique<nn::Policy>(pol_cfg, uint64_t(2));
    Rng rng(5);
    {
      NoGradGuard ng;
      std::vector<double> qm(7), qs(7), ar(7);
      for (int j = 0; j < 7; ++j)
        qm[size_t(j)] = 0.1 * j, qs[size_t(j)] = 0.3 + 0.05 * j, ar[size_t(j)] = 0.04;
      wm->encoder->proprio->set(qm, qs, ar, 0.2, 0.01);
      wm->dyn->proprio->set(qm, qs, ar, 0.2, 0.01);
      policy->proprio->set(qm, qs, ar, 0.2, 0.01);
    }
    wm->eval(), policy->eval();
    write_random_perception_model(path, *wm, *policy, 0.0, rng);
  }
};

}  // namespace wm::testing
