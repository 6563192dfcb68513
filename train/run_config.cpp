#include "train/run_config.h"

#include <cmath>
#include <filesystem>
#include <fstream>
#include <set>

namespace wm::train {

const char* action_source_name(ActionSource a) {
  return a == ActionSource::kFiniteDifference ? "finite_difference" : "logged_velocity";
}

namespace {
nlohmann::json load_chain(const std::string& path, std::set<std::string>& seen) {
  const std::string key = std::filesystem::weakly_canonical(path).string();
  if (!seen.insert(key).second) throw ConfigError(path + ": 'base' chain loops back to this file");
  std::ifstream in(path);
  if (!in) throw ConfigError(path + ": cannot open config file");
  nlohmann::json j;
  try {
    j = nlohmann::json::parse(in);
  } catch (const nlohmann::json::parse_error& e) {
    throw ConfigError(path + ": not valid JSON: " + e.what());
  }
  if (!j.is_object()) throw ConfigError(path + ": the config must be a JSON object");
  if (!j.contains("base")) return j;
  if (!j["base"].is_string()) throw ConfigError(path + ": 'base': expected a file name");
  const std::string base =
      (std::filesystem::path(path).parent_path() / j["base"].get<std::string>()).lexically_normal().string();
  nlohmann::json merged = load_chain(base, seen);
  j.erase("base");
  merged.merge_patch(j);
  return merged;
}
}  // namespace

nlohmann::json load_config_with_base(const std::string& path) {
  std::set<std::string> seen;
  return load_chain(path, seen);
}

DataConfig read_data_config(ConfigReader& r) {
  DataConfig d;
  d.features = r.string("features", "");
  d.backbone = r.string("backbone");
  if (r.has("sigma")) {
    const std::vector<double> s = r.numbers("sigma", 4);
    for (int i = 0; i < 4; ++i)
      if (!(s[i] > 0)) r.fail("sigma", "every component must be positive");
    d.sigma = std::array<double, 4>{s[0], s[1], s[2], s[3]};
  }
  d.action =
      r.choice("action", {"finite_difference", "logged_velocity"}, "finite_difference") == "logged_velocity"
          ? ActionSource::kLoggedVelocity
          : ActionSource::kFiniteDifference;
  r.finish();
  return d;
}

OptimConfig read_optim_config(ConfigReader& r) {
  OptimConfig o;
  o.lr = r.number_in("lr", 1e-8, 1.0, o.lr);
  o.weight_decay = r.number_in("weight_decay", 0.0, 1.0, o.weight_decay);
  if (r.has("betas")) {
    const std::vector<double> b = r.numbers("betas", 2);
    if (!(b[0] >= 0 && b[0] < 1 && b[1] >= 0 && b[1] < 1)) r.fail("betas", "both must lie in [0, 1)");
    o.beta1 = b[0], o.beta2 = b[1];
  }
  o.eps = r.number_in("eps", 0.0, 1.0, o.eps);
  o.clip_norm = r.number_in("clip_norm", 0.0, 1e6, o.clip_norm);
  o.warmup_steps = r.integer_in("warmup_steps", 0, int64_t(1) << 40, o.warmup_steps);
  o.min_lr = r.number_in("min_lr", 0.0, o.lr, std::min(o.min_lr, o.lr));
  r.finish();
  return o;
}

LoopConfig read_loop_config(ConfigReader& r) {
  LoopConfig l;
  l.batch = r.integer_in("batch", 1, 1 << 16, l.batch);
  l.windows_per_run = r.integer_in("windows_per_run", 1, l.batch, std::min(l.windows_per_run, l.batch));
  l.hindsight_goals = r.number_in("hindsight_goals", 0.0, 1.0, l.hindsight_goals);
  l.shift_cells = int(r.integer_in("shift_cells", 0, 16, l.shift_cells));
  l.max_epochs = r.integer_in("max_epochs", 1, int64_t(1) << 30, l.max_epochs);
  l.patience = r.integer_in("patience", 1, int64_t(1) << 30, l.patience);
  l.checkpoint_every_steps =
      r.integer_in("checkpoint_every_steps", 1, int64_t(1) << 40, l.checkpoint_every_steps);
  l.max_steps = r.integer_in("max_steps", 0, int64_t(1) << 40, l.max_steps);
  l.validation_batch = r.integer_in("validation_batch", 1, 1 << 16, l.validation_batch);
  l.seed = uint64_t(r.integer_in("seed", 0, int64_t(1) << 62, 0));
  l.threads = int(r.integer_in("threads", 0, 1024, 0));
  r.finish();
  return l;
}

nn::WorldModelConfig read_world_model_config(ConfigReader& r) {
  nn::WorldModelConfig c;
  c.latent = r.integer_in("latent", 1, 1 << 14, c.latent);
  c.layers = int(r.integer_in("layers", 1, 256, c.layers));
  c.heads = int(r.integer_in("heads", 1, 256, c.heads));
  if (c.latent % c.heads)
    r.fail("heads", "latent (" + std::to_string(c.latent) + ") must be divisible by heads");
  c.ff = r.integer_in("ff", 1, 1 << 16, c.ff);
  c.history = int(r.integer_in("history", 0, 1000, c.history));
  if (r.has("adapter_widths")) {
    const std::vector<double> w = r.numbers("adapter_widths");
    if (w.empty()) r.fail("adapter_widths", "needs at least one stage");
    c.adapter_widths.clear();
    for (double x : w) {
      if (x < 1 || x != std::floor(x)) r.fail("adapter_widths", "widths must be positive integers");
      c.adapter_widths.push_back(int64_t(x));
    }
  }
  c.pool = int(r.integer_in("pool", 1, 64, c.pool));
  c.groups = int(r.integer_in("groups", 1, 1024, c.groups));
  for (int64_t w : c.adapter_widths)
    if (w % c.groups) r.fail("groups", "every adapter width must be divisible by groups");
  c.anchor_seed = uint64_t(r.integer_in("anchor_seed", 0, int64_t(1) << 62, int64_t(c.anchor_seed)));
  c.dynamics_hidden = r.integer_in("dynamics_hidden", 1, 1 << 16, c.dynamics_hidden);
  c.error_hidden = r.integer_in("error_hidden", 1, 1 << 16, c.error_hidden);
  c.normalize_proprio = r.boolean("normalize_proprio", c.normalize_proprio);
  c.mask_moments = r.boolean("mask_moments", c.mask_moments);
  r.finish();
  return c;
}

}  // namespace wm::train
