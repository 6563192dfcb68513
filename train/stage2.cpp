#include "train/stage2.h"

#include <omp.h>

#include <chrono>
#include <cmath>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <optional>

#include "core/autograd.h"
#include "core/fnv1a.h"
#include "core/safetensors.h"
#include "train/plot.h"
#include "train/proprio_stats.h"
#include "train/stage2_eval.h"
#include "train/stage2_latent_cache.h"

namespace wm::train {

namespace fs = std::filesystem;

nn::PolicyConfig read_policy_config(ConfigReader& r) {
  nn::PolicyConfig c;
  c.latent = r.integer_in("latent", 1, 1 << 14, c.latent);
  c.layers = int(r.integer_in("layers", 1, 256, c.layers));
  c.heads = int(r.integer_in("heads", 1, 256, c.heads));
  if (c.latent % c.heads)
    r.fail("heads", "latent (" + std::to_string(c.latent) + ") must be divisible by heads");
  c.ff = r.integer_in("ff", 1, 1 << 16, c.ff);
  c.history = int(r.integer_in("history", 0, 1000, c.history));
  c.normalize_proprio = r.boolean("normalize_proprio", c.normalize_proprio);
  r.finish();
  return c;
}

Stage2Config load_stage2_config(const std::string& path) {
  const nlohmann::json raw = load_config_with_base(path);
  ConfigReader root(raw, path);
  Stage2Config c;
  c.path = path;
  if (root.integer("stage") != 2)
    root.fail("stage", "this is a Stage 2 config reader; the config says stage " +
                           std::to_string(root.integer("stage")));
  c.out = root.string("out");
  {
    ConfigReader wm = root.child("world_model");
    const std::string stage1 = wm.string("config");
    const std::string stage1_path = (fs::path(path).parent_path() / stage1).lexically_normal().string();
    try {
      c.world_model = load_stage1_config(stage1_path);
    } catch (const std::exception& e) {
      throw ConfigError(path + ": 'world_model.config' (" + stage1_path + "): " + e.what());
    }
    c.world_model_path = wm.string("weights", (fs::path(c.world_model.out) / "best.safetensors").string());
    wm.finish();
  }
  ConfigReader data = root.child("data");
  c.data = read_data_config(data);
  ConfigReader policy = root.child("policy", true);
  c.policy = read_policy_config(policy);
  ConfigReader loss = root.child("loss", true);
  c.loss = read_stage2_loss_config(loss);
  ConfigReader runtime = root.child("runtime", true);
  c.predicted_error_gain = runtime.boolean("predicted_error_gain", true);
  runtime.finish();
  ConfigReader optim = root.child("optim", true);
  c.optim = read_optim_config(optim);
  ConfigReader loop = root.child("train", true);
  c.loop = read_loop_config(loop);
  root.string("description", "");  // free text for people
  root.finish();
  // The joint and action sizes are the world model's; latent and history must agree with it.
  c.policy.q_dim = c.world_model.model.q_dim;
  c.policy.action_dim = c.world_model.model.action_dim;
  check_policy_fits_world_model(c);
  c.identity = raw;
  c.identity.erase("out");
  c.identity.erase("description");
  c.identity.erase("world_model");
  if (c.identity.contains("data")) c.identity["data"].erase("features");
  return c;
}

void check_policy_fits_world_model(const Stage2Config& c) {
  const nn::WorldModelConfig& m = c.world_model.model;
  if (c.policy.latent != m.latent)
    throw ConfigError(c.path + ": 'policy.latent' is " + std::to_string(c.policy.latent) +
                      ", the world model's latent is " + std::to_string(m.latent) + " (" +
                      c.world_model.path + "): the policy reads its latents");
  if (c.policy.history != m.history)
    throw ConfigError(c.path + ": 'policy.history' is " + std::to_string(c.policy.history) +
                      ", the world model's history is " + std::to_string(m.history) + " (" +
                      c.world_model.path + "): both read the same h+1 steps");
}

std::string file_hash(const std::string& path) {
  std::ifstream in(path, std::ios::binary);
  if (!in) throw std::runtime_error(path + ": cannot open");
  Fnv1a64 h;
  std::vector<char> buf(1 << 20);
  while (in) {
    in.read(buf.data(), std::streamsize(buf.size()));
    h.add(buf.data(), size_t(in.gcount()));
  }
  return h.hex();
}

std::string world_model_weights(const Stage2Config& cfg, const Stage2RunOptions& run) {
  return run.world_model.empty() ? cfg.world_model_path : run.world_model;
}

std::unique_ptr<nn::WorldModel> load_frozen_world_model(const Stage2Config& cfg, const std::string& weights,
                                                        const nlohmann::json& data_fingerprint,
                                                        std::string* identity) {
  auto wm = std::make_unique<nn::WorldModel>(cfg.world_model.model, cfg.world_model.loop.seed);
  load_stage1_weights(*wm, weights, cfg.world_model, data_fingerprint);
  wm->freeze();  // no gradient is accumulated into it, and it is in no optimizer
  wm->eval();
  if (identity) *identity = file_hash(weights);
  return wm;
}

namespace {

// The Stage 2 fingerprint: the dataset's and the world model's identity.
nlohmann::json stage2_fingerprint(const data::FeatureInfo& info, const std::string& wm_identity) {
  nlohmann::json f = dataset_fingerprint(info);
  f["world_model"] = wm_identity;
  return f;
}

struct Sets {
  std::unique_ptr<data::FeatureDatasetReader> reader;
  std::string features;
};

Sets open_data(const Stage2Config& cfg, const StageRunOptions& run) {
  Sets s;
  s.features = features_path(cfg.data, run, cfg.path);
  s.reader = data::FeatureDatasetReader::open(s.features);
  check_dataset(cfg.data, cfg.world_model.model, s.reader->info(), s.features);
  return s;
}

class Stage2Task : public TrainingTask {
 public:
  Stage2Task(const nn::WorldModel& wm, nn::Policy& policy, const TrajectorySet& train,
             const TrajectorySet& val, const Stage2Config& cfg, bool show_progress)
      : wm_(wm), policy_(policy), train_(train), val_(val), cfg_(cfg), batches_(train, cfg.loop) {
    // Hindsight goals and shifts change the world model's input every epoch; then the training latents are
    // computed per batch (a cache would rarely cover one). Validation always reads the windows as logged.
    const bool cache_train = cfg.loop.hindsight_goals == 0 && cfg.loop.shift_cells == 0;
    const auto start = std::chrono::steady_clock::now();
    if (cache_train) train_cache_.emplace(wm, train, cfg.loop.validation_batch);
    val_cache_.emplace(wm, val, cfg.loop.validation_batch);
    if (show_progress)
      std::fprintf(stderr,
                   "stage2: frozen world model latents of %lld %s windows cached (%.1f MB) in %.1f s\n",
                   (long long)((cache_train ? train_cache_->windows() : 0) + val_cache_->windows()),
                   cache_train ? "training and validation" : "validation",
                   double((cache_train ? train_cache_->bytes() : 0) + val_cache_->bytes()) / 1e6,
                   std::chrono::duration<double>(std::chrono::steady_clock::now() - start).count());
  }
  nn::Module& trained_module() override { return policy_; }
  int64_t batches_per_epoch() const override { return batches_.size(); }

  Tensor loss(int64_t epoch, int64_t i, Scalars& terms) override {
    const Stage2Outputs o = forward(train_cache_, batch(train_cache_, train_, batches_.get(epoch, i)));
    terms = {{"l_bc", o.l_bc.item()},
             {"l_next", o.l_next.item()},
             {"l_contract", o.l_contract.item()},
             {"l_near", o.l_near.item()}};
    return o.loss;
  }

  // Sample-weighted means of the terms over the validation split; the objective is the configured total.
  double validate(Scalars& out) override {
    NoGradGuard no_grad;
    const int K = cfg_.loss.K;
    double bc = 0, next = 0, contract = 0, near = 0, n = 0, n_next = 0, n_cur = 0, mae_next = 0,
           contracting = 0;
    for (const auto& w : ordered_batches(val_, cfg_.loop.validation_batch)) {
      const WindowBatch b = batch(val_cache_, val_, w);
      const Stage2Outputs o = forward(val_cache_, b);
      const float *m0 = b.m_t.data<float>(), *m1 = b.m_tp1.data<float>();
      const Tensor e1 = o.e_hat_next.contiguous(), d = o.d_hat.contiguous();
      double pairs = 0, cur = 0;
      for (int64_t s = 0; s < b.B; ++s) {
        const bool both = m0[s] > 0 && m1[s] > 0;
        pairs += both, cur += m0[s] > 0;
        if (both)
          for (int c = 0; c < 4; ++c)
            mae_next += std::abs(e1.data<float>()[s * 4 + c] - b.e_tp1.data<float>()[s * 4 + c]);
        if (m0[s] > 0) contracting += d.data<float>()[s * (K + 1) + K] < d.data<float>()[s * (K + 1)];
      }
      bc += o.l_bc.item() * double(b.B), n += double(b.B);
      next += o.l_next.item() * pairs, n_next += pairs;
      contract += o.l_contract.item() * cur, near += o.l_near.item() * cur, n_cur += cur;
    }
    bc /= n;
    next = n_next > 0 ? next / n_next : 0, mae_next = n_next > 0 ? mae_next / (4 * n_next) : 0;
    contract = n_cur > 0 ? contract / n_cur : 0, near = n_cur > 0 ? near / n_cur : 0;
    contracting = n_cur > 0 ? contracting / n_cur : 0;
    out = {{"l_bc", bc},
           {"l_next", next},
           {"l_contract", contract},
           {"l_near", near},
           {"next_error_mae", mae_next},
           {"contracting_share", contracting}};
    return bc + cfg_.loss.lambda_n * next + cfg_.loss.lambda_c * contract + cfg_.loss.lambda_0 * near;
  }

 private:
  // The batch of these windows: without images when the cache holds their latents (no frame is widened).
  WindowBatch batch(const std::optional<Stage2LatentCache>& cache, const TrajectorySet& set,
                    const std::vector<WindowRef>& windows) const {
    return make_batch(set, windows, wm_.cfg.history, !(cache && cache->covers(windows)));
  }
  // Its loss terms, on the cached latents where the cache holds them.
  Stage2Outputs forward(const std::optional<Stage2LatentCache>& cache, const WindowBatch& b) const {
    if (!cache || !cache->covers(b.windows)) return stage2_forward(wm_, policy_, b, cfg_.loss);
    const Stage2Latents z = cache->gather(b.windows);
    return stage2_forward(wm_, policy_, b, cfg_.loss, &z);
  }

  const nn::WorldModel& wm_;
  nn::Policy& policy_;
  const TrajectorySet &train_, &val_;
  const Stage2Config& cfg_;
  EpochBatches batches_;
  std::optional<Stage2LatentCache> train_cache_, val_cache_;
};

}  // namespace

TrainResult train_stage2(const Stage2Config& cfg, const Stage2RunOptions& run) {
  if (cfg.loop.threads > 0) omp_set_num_threads(cfg.loop.threads);
  const Sets data = open_data(cfg, run);
  const data::FeatureInfo& info = data.reader->info();
  if (info.split.train.empty() || info.split.val.empty())
    throw std::runtime_error(
        data.features + ": Stage 2 needs training and validation trajectories; the split has " +
        std::to_string(info.split.train.size()) + " and " + std::to_string(info.split.val.size()));
  std::string wm_id;
  const std::string weights = world_model_weights(cfg, run);
  const auto wm = load_frozen_world_model(cfg, weights, dataset_fingerprint(info), &wm_id);
  const TrajectorySet train = TrajectorySet::load(*data.reader, info.split.train, cfg.data.action);
  if (cfg.loop.shift_cells > 0 && (info.frame_width <= 0 || info.frame_height <= 0))
    throw std::runtime_error(data.features +
                             ": records no frame size (frame_width, frame_height), which "
                             "train.shift_cells needs; label it again with this version");
  const TrajectorySet val = TrajectorySet::load(*data.reader, info.split.val, cfg.data.action);
  nn::Policy policy(cfg.policy, cfg.loop.seed);
  // A resumed run reads the same statistics back from its checkpoint.
  if (cfg.policy.normalize_proprio) fit_policy_norm(policy, train);
  Stage2Task task(*wm, policy, train, val, cfg, run.show_progress);
  TrainerOptions o;
  o.optim = cfg.optim, o.loop = cfg.loop;
  o.run_dir = run_dir(cfg.out, run, cfg.path);
  o.resume = run.resume;
  o.stage = "stage2";
  o.config = cfg.identity;
  o.fingerprint = stage2_fingerprint(info, wm_id);
  o.stop = run.stop;
  o.show_progress = run.show_progress;
  if (run.show_progress)
    std::fprintf(stderr,
                 "stage2: policy %lld parameters, world model %s (%lld parameters, frozen); %zu training "
                 "trajectories (%lld windows, %lld batches/epoch), %zu validation\n",
                 (long long)policy.num_parameters(), weights.c_str(), (long long)wm->num_parameters(),
                 train.trajectories.size(), (long long)train.all_windows().size(),
                 (long long)task.batches_per_epoch(), val.trajectories.size());
  const TrainResult r = run_training(task, o);
  plot_training_curves((fs::path(o.run_dir) / "metrics.jsonl").string(),
                       (fs::path(o.run_dir) / "curves.png").string(), "Stage 2: " + cfg.path);
  return r;
}

nlohmann::json evaluate_stage2_run(const Stage2Config& cfg, const Stage2RunOptions& run,
                                   const std::string& split, std::string* markdown) {
  if (cfg.loop.threads > 0) omp_set_num_threads(cfg.loop.threads);
  const Sets data = open_data(cfg, run);
  const data::FeatureInfo& info = data.reader->info();
  const std::vector<int64_t>* indices = &split_indices(info, split, data.features);
  std::string wm_id;
  const std::string wm_weights = world_model_weights(cfg, run);
  const auto wm = load_frozen_world_model(cfg, wm_weights, dataset_fingerprint(info), &wm_id);

  const std::string dir = run_dir(cfg.out, run, cfg.path);
  const std::string weights = (fs::path(dir) / "best.safetensors").string();
  if (!fs::exists(weights)) throw std::runtime_error(weights + ": no such file (train the stage first)");
  const SafetensorsFile f = load_safetensors(weights);
  const CheckpointMeta meta = read_checkpoint_meta(f.metadata, weights);
  if (meta.stage != "stage2")
    throw std::runtime_error(weights + ": " + meta.stage + " weights, expected stage2");
  if (meta.config.value("policy", nlohmann::json::object()) !=
      cfg.identity.value("policy", nlohmann::json::object()))
    throw std::runtime_error(weights + ": trained with policy sizes " +
                             meta.config.value("policy", nlohmann::json()).dump() + ", the config " +
                             cfg.path + " says " + cfg.identity.value("policy", nlohmann::json()).dump());
  check_fingerprint(meta.fingerprint, stage2_fingerprint(info, wm_id), weights);
  nn::Policy policy(cfg.policy, cfg.loop.seed);
  policy.load_state_dict(f, true);
  policy.eval();

  const TrajectorySet part = TrajectorySet::load(*data.reader, *indices, cfg.data.action);
  nlohmann::json report =
      evaluate_stage2(*wm, policy, part, mean_action(*data.reader, info.split.train, cfg.data.action),
                      cfg.loss, cfg.loop.validation_batch);
  report["split"] = split;
  report["weights"] = weights;
  report["world_model"] = wm_weights;
  report["world_model_identity"] = wm_id;
  report["features"] = data.features;
  report["config"] = cfg.path;
  report["predicted_error_gain"] = cfg.predicted_error_gain;
  const std::string md = stage2_report_markdown(report);
  write_eval_report(dir, split, report, md, "Stage 2: " + cfg.path);
  if (markdown) *markdown = md;
  return report;
}

}  // namespace wm::train
