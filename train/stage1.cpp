#include "train/stage1.h"

#include <omp.h>

#include <cmath>
#include <cstdio>
#include <filesystem>
#include <fstream>

#include "core/autograd.h"
#include "core/fnv1a.h"
#include "core/rng.h"
#include "core/safetensors.h"
#include "train/plot.h"
#include "train/proprio_stats.h"
#include "train/stage1_eval.h"

namespace wm::train {

namespace fs = std::filesystem;

Stage1Config parse_stage1_config(ConfigReader& root, const nlohmann::json& raw) {
  Stage1Config c;
  c.path = root.where();
  if (root.integer("stage") != 1)
    root.fail("stage",
              "this is a Stage 1 command; the config says stage " + std::to_string(root.integer("stage")));
  c.out = root.string("out");
  ConfigReader data = root.child("data");
  c.data = read_data_config(data);
  ConfigReader model = root.child("model", true);
  c.model = read_world_model_config(model);
  ConfigReader loss = root.child("loss", true);
  c.loss = read_stage1_loss_config(loss);
  if (!c.loss.latent && c.loss.lambda_e == 0 && c.loss.lambda_f == 0 && c.loss.lambda_delta == 0)
    root.fail("loss", "every term is switched off (latent false, lambda_e = lambda_f = lambda_delta = 0)");
  ConfigReader optim = root.child("optim", true);
  c.optim = read_optim_config(optim);
  ConfigReader loop = root.child("train", true);
  c.loop = read_loop_config(loop);
  root.string("description", "");  // free text for people
  root.finish();
  c.identity = raw;
  c.identity.erase("out");
  c.identity.erase("description");
  if (c.identity.contains("data")) c.identity["data"].erase("features");
  return c;
}

Stage1Config load_stage1_config(const std::string& path) {
  const nlohmann::json raw = load_config_with_base(path);
  ConfigReader root(raw, path);
  return parse_stage1_config(root, raw);
}

nlohmann::json dataset_fingerprint(const data::FeatureInfo& info) {
  // Over the channel map's float bits: equal maps give equal sums, bit for bit.
  Fnv1a64 h;
  h.add_elements(info.channel_map.mean);
  h.add_elements(info.channel_map.components);
  h.add_elements(info.channel_map.variance);
  return {{"backbone", info.backbone},
          {"sigma", std::vector<double>(info.sigma.begin(), info.sigma.end())},
          {"channel_map", h.hex()}};
}

void check_dataset(const DataConfig& data, const nn::WorldModelConfig& model, const data::FeatureInfo& info,
                   const std::string& path) {
  const std::string& id = info.backbone;
  const bool backbone_ok =
      id == data.backbone || (id.rfind(data.backbone, 0) == 0 && id.size() > data.backbone.size() &&
                              (id[data.backbone.size()] == '_' || id[data.backbone.size()] == '('));
  if (!backbone_ok)
    throw std::runtime_error(path + ": labeled with backbone '" + id + "', the config's data.backbone is '" +
                             data.backbone + "'");
  if (!info.has_sigma)
    throw std::runtime_error(path + ": has no σ (labeling did not finish; wmvs label --resume)");
  if (data.sigma) {
    for (int i = 0; i < 4; ++i)
      if (std::abs(info.sigma[i] - (*data.sigma)[i]) > 1e-6 * std::abs((*data.sigma)[i])) {
        char msg[256];
        std::snprintf(msg, sizeof msg,
                      ": σ = [%.6g, %.6g, %.6g, %.6g], the config's data.sigma = [%.6g, %.6g, %.6g, %.6g]",
                      info.sigma[0], info.sigma[1], info.sigma[2], info.sigma[3], (*data.sigma)[0],
                      (*data.sigma)[1], (*data.sigma)[2], (*data.sigma)[3]);
        throw std::runtime_error(path + msg);
      }
  }
  const int64_t channels =
      info.channel_map.dim > 0
          ? int64_t(info.channel_map.components.size() / size_t(info.channel_map.dim)) + 1
          : 0;
  if (channels != model.in_channels)
    throw std::runtime_error(path + ": the channel map gives " + std::to_string(channels) +
                             "-channel adapter inputs, the model takes " + std::to_string(model.in_channels));
}

std::string features_path(const DataConfig& data, const StageRunOptions& run,
                          const std::string& config_path) {
  const std::string p = run.features.empty() ? data.features : run.features;
  if (p.empty())
    throw std::runtime_error(config_path + ": no data.features in the config and no --features given");
  return p;
}

const std::vector<int64_t>& split_indices(const data::FeatureInfo& info, const std::string& split,
                                          const std::string& features) {
  const std::vector<int64_t>* indices = split == "train"  ? &info.split.train
                                        : split == "val"  ? &info.split.val
                                        : split == "test" ? &info.split.test
                                                          : nullptr;
  if (!indices) throw std::invalid_argument("--split must be train, val or test, got '" + split + "'");
  if (indices->empty()) throw std::runtime_error(features + ": the " + split + " split is empty");
  return *indices;
}

void write_eval_report(const std::string& dir, const std::string& split, const nlohmann::json& report,
                       const std::string& markdown, const std::string& plot_title) {
  write_text_atomic((fs::path(dir) / ("eval_" + split + ".json")).string(), report.dump(2) + "\n");
  write_text_atomic((fs::path(dir) / ("eval_" + split + ".md")).string(), markdown);
  plot_training_curves((fs::path(dir) / "metrics.jsonl").string(), (fs::path(dir) / "curves.png").string(),
                       plot_title);
}

std::string run_dir(const std::string& out, const StageRunOptions& run, const std::string&) {
  return run.out.empty() ? out : run.out;
}

namespace {

class Stage1Task : public TrainingTask {
 public:
  Stage1Task(nn::WorldModel& model, const TrajectorySet& train, const TrajectorySet& val,
             const Stage1Config& cfg)
      : model_(model), train_(train), val_(val), cfg_(cfg), batches_(train, cfg.loop) {}
  nn::Module& trained_module() override { return model_; }
  int64_t batches_per_epoch() const override { return batches_.size(); }

  Tensor loss(int64_t epoch, int64_t i, Scalars& terms) override {
    const WindowBatch b = make_batch(train_, batches_.get(epoch, i), model_.cfg.history);
    const Stage1Outputs o = stage1_forward(model_, b, cfg_.loss);
    terms = {{"l_z_smooth_l1", o.l_z_smooth_l1.item()},
             {"l_z_cosine", o.l_z_cosine.item()},
             {"l_e_current", o.l_e_current.item()},
             {"l_e_next", o.l_e_next.item()}};
    if (o.l_e_delta.defined()) terms.push_back({"l_e_delta", o.l_e_delta.item()});
    return o.loss;
  }

  double validate(Scalars& out) override {
    NoGradGuard no_grad;
    double sl1 = 0, cos = 0, e_cur = 0, e_next = 0, n = 0, n_cur = 0, n_next = 0, mae_next = 0;
    double e_delta = 0, n_both = 0;
    for (const auto& w : ordered_batches(val_, cfg_.loop.validation_batch)) {
      const WindowBatch b = make_batch(val_, w, model_.cfg.history);
      const Stage1Outputs o = stage1_forward(model_, b, cfg_.loss);
      const double B = double(b.B);
      double cur_count = 0, next_count = 0, both_count = 0, abs_next = 0;
      const float* m0 = b.m_t.data<float>();
      const float* m1 = b.m_tp1.data<float>();
      const Tensor e1 = o.e_hat_tp1.contiguous();
      for (int64_t s = 0; s < b.B; ++s) {
        cur_count += 4 * m0[s], next_count += 4 * m1[s], both_count += 4 * m0[s] * m1[s];
        if (m1[s] > 0)
          for (int c = 0; c < 4; ++c)
            abs_next += std::abs(e1.data<float>()[s * 4 + c] - b.e_tp1.data<float>()[s * 4 + c]);
      }
      sl1 += o.l_z_smooth_l1.item() * B, cos += o.l_z_cosine.item() * B, n += B;
      e_cur += o.l_e_current.item() * cur_count, n_cur += cur_count;
      e_next += o.l_e_next.item() * next_count, n_next += next_count;
      mae_next += abs_next;
      if (o.l_e_delta.defined()) e_delta += o.l_e_delta.item() * both_count, n_both += both_count;
    }
    sl1 /= n, cos /= n;
    e_cur = n_cur > 0 ? e_cur / n_cur : 0, e_next = n_next > 0 ? e_next / n_next : 0;
    mae_next = n_next > 0 ? mae_next / n_next : 0;
    out = {{"l_z_smooth_l1", sl1},
           {"l_z_cosine", cos},
           {"l_e_current", e_cur},
           {"l_e_next", e_next},
           {"next_error_mae", mae_next}};
    double objective =
        (cfg_.loss.latent ? sl1 + cos : 0.0) + cfg_.loss.lambda_e * e_cur + cfg_.loss.lambda_f * e_next;
    if (cfg_.loss.lambda_delta > 0) {
      e_delta = n_both > 0 ? e_delta / n_both : 0;
      out.push_back({"l_e_delta", e_delta});
      objective += cfg_.loss.lambda_delta * e_delta;
    }
    return objective;
  }

 private:
  nn::WorldModel& model_;
  const TrajectorySet &train_, &val_;
  const Stage1Config& cfg_;
  EpochBatches batches_;
};

}  // namespace

TrainResult train_stage1(const Stage1Config& cfg, const StageRunOptions& run) {
  if (cfg.loop.threads > 0) omp_set_num_threads(cfg.loop.threads);
  const std::string features = features_path(cfg.data, run, cfg.path);
  const auto reader = data::FeatureDatasetReader::open(features);
  const data::FeatureInfo& info = reader->info();
  check_dataset(cfg.data, cfg.model, info, features);
  if (info.split.train.empty() || info.split.val.empty())
    throw std::runtime_error(
        features + ": Stage 1 needs training and validation trajectories; the split has " +
        std::to_string(info.split.train.size()) + " and " + std::to_string(info.split.val.size()));
  const TrajectorySet train = TrajectorySet::load(*reader, info.split.train, cfg.data.action);
  if (cfg.loop.shift_cells > 0 && (info.frame_width <= 0 || info.frame_height <= 0))
    throw std::runtime_error(features +
                             ": records no frame size (frame_width, frame_height), which "
                             "train.shift_cells needs; label it again with this version");
  const TrajectorySet val = TrajectorySet::load(*reader, info.split.val, cfg.data.action);
  if (train.channels != cfg.model.in_channels)
    throw std::runtime_error(features + ": inputs have " + std::to_string(train.channels) +
                             " channels, the model " + std::to_string(cfg.model.in_channels));
  nn::WorldModel model(cfg.model, cfg.loop.seed);
  // A resumed run reads the same statistics back from its checkpoint.
  if (cfg.model.normalize_proprio) fit_proprio_norm(model, train);
  Stage1Task task(model, train, val, cfg);
  TrainerOptions o;
  o.optim = cfg.optim, o.loop = cfg.loop;
  o.run_dir = run_dir(cfg.out, run, cfg.path);
  o.resume = run.resume;
  o.stage = "stage1";
  o.config = cfg.identity;
  o.fingerprint = dataset_fingerprint(info);
  o.stop = run.stop;
  o.show_progress = run.show_progress;
  if (run.show_progress)
    std::fprintf(stderr,
                 "stage1: %lld parameters; %zu training trajectories (%lld windows, %lld batches/epoch), %zu "
                 "validation\n",
                 (long long)model.num_parameters(), train.trajectories.size(),
                 (long long)train.all_windows().size(), (long long)task.batches_per_epoch(),
                 val.trajectories.size());
  const TrainResult r = run_training(task, o);
  plot_training_curves((fs::path(o.run_dir) / "metrics.jsonl").string(),
                       (fs::path(o.run_dir) / "curves.png").string(), "Stage 1: " + cfg.path);
  return r;
}

void load_stage1_weights(nn::WorldModel& model, const std::string& path, const Stage1Config& cfg,
                         const nlohmann::json& fingerprint) {
  if (!fs::exists(path)) throw std::runtime_error(path + ": no such file (train the stage first)");
  const SafetensorsFile f = load_safetensors(path);
  const CheckpointMeta meta = read_checkpoint_meta(f.metadata, path);
  if (meta.stage != "stage1")
    throw std::runtime_error(path + ": " + meta.stage + " weights, expected stage1");
  if (meta.config.value("model", nlohmann::json::object()) !=
      cfg.identity.value("model", nlohmann::json::object()))
    throw std::runtime_error(path + ": trained with model sizes " +
                             meta.config.value("model", nlohmann::json()).dump() + ", the config " +
                             cfg.path + " says " + cfg.identity.value("model", nlohmann::json()).dump());
  check_fingerprint(meta.fingerprint, fingerprint, path);
  try {
    model.load_state_dict(f, true);
  } catch (const std::exception& e) {
    const std::string what = e.what();
    // Weights from before the input-normalization buffers existed lack exactly those names.
    if (what.find(".proprio.") != std::string::npos && what.find("missing") != std::string::npos)
      throw std::runtime_error(what +
                               " (written by an older version, before the world model kept its input "
                               "statistics: train it again)");
    throw;
  }
}

nlohmann::json evaluate_stage1_run(const Stage1Config& cfg, const StageRunOptions& run,
                                   const std::string& split, std::string* markdown) {
  if (cfg.loop.threads > 0) omp_set_num_threads(cfg.loop.threads);
  const std::string features = features_path(cfg.data, run, cfg.path);
  const auto reader = data::FeatureDatasetReader::open(features);
  const data::FeatureInfo& info = reader->info();
  check_dataset(cfg.data, cfg.model, info, features);
  const std::vector<int64_t>* indices = &split_indices(info, split, features);
  const std::string dir = run_dir(cfg.out, run, cfg.path);
  const std::string weights = (fs::path(dir) / "best.safetensors").string();
  nn::WorldModel model(cfg.model, cfg.loop.seed);
  load_stage1_weights(model, weights, cfg, dataset_fingerprint(info));
  model.eval();
  const TrajectorySet part = TrajectorySet::load(*reader, *indices, cfg.data.action);
  nlohmann::json report = evaluate_stage1(model, part, mean_label(*reader, info.split.train), cfg.loss,
                                          cfg.loop.validation_batch);
  report["split"] = split;
  report["weights"] = weights;
  report["features"] = features;
  report["config"] = cfg.path;
  const std::string md = stage1_report_markdown(report);
  write_eval_report(dir, split, report, md, "Stage 1: " + cfg.path);
  if (markdown) *markdown = md;
  return report;
}

}  // namespace wm::train
