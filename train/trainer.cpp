#include "train/trainer.h"

#include <cmath>
#include <csignal>
#include <cstdio>
#include <cstdlib>
#include <filesystem>
#include <fstream>
#include <sstream>
#include <stdexcept>

#include "core/lr_schedule.h"
#include "core/progress.h"
#include "core/safetensors.h"

namespace wm::train {

namespace fs = std::filesystem;

std::map<std::string, std::string> checkpoint_metadata(const std::string& stage, const nlohmann::json& config,
                                                       const nlohmann::json& fingerprint,
                                                       const nlohmann::json& position) {
  return {{"format", kCheckpointFormat},
          {"version", std::to_string(kCheckpointVersion)},
          {"stage", stage},
          {"config", config.dump()},
          {"fingerprint", fingerprint.dump()},
          {"position", position.dump()}};
}

CheckpointMeta read_checkpoint_meta(const std::map<std::string, std::string>& m, const std::string& path) {
  auto get = [&](const char* key) -> const std::string& {
    auto it = m.find(key);
    if (it == m.end()) throw std::runtime_error(path + ": not a wmvs checkpoint (no '" + key + "' metadata)");
    return it->second;
  };
  if (get("format") != kCheckpointFormat)
    throw std::runtime_error(path + ": format '" + get("format") + "', expected '" + kCheckpointFormat + "'");
  if (get("version") != std::to_string(kCheckpointVersion))
    throw std::runtime_error(path + ": checkpoint version " + get("version") + ", this build reads version " +
                             std::to_string(kCheckpointVersion));
  CheckpointMeta meta;
  meta.stage = get("stage");
  try {
    meta.config = nlohmann::json::parse(get("config"));
    meta.fingerprint = nlohmann::json::parse(get("fingerprint"));
    meta.position = nlohmann::json::parse(get("position"));
  } catch (const nlohmann::json::exception& e) {
    throw std::runtime_error(path + ": malformed checkpoint metadata: " + e.what());
  }
  return meta;
}

void check_fingerprint(const nlohmann::json& stored, const nlohmann::json& actual, const std::string& what) {
  std::string diff;
  for (auto it = stored.begin(); it != stored.end(); ++it) {
    if (!actual.contains(it.key())) {
      diff += "; '" + it.key() + "' missing from the data";
    } else if (actual[it.key()] != it.value()) {
      diff += "; " + it.key() + " is " + actual[it.key()].dump() + ", " + what + " has " + it.value().dump();
    }
  }
  if (!diff.empty()) throw std::runtime_error("the data disagrees with " + what + diff.substr(1));
}

namespace {

std::vector<NamedTensor> prefixed(const std::vector<NamedTensor>& ts, const std::string& prefix) {
  std::vector<NamedTensor> out;
  out.reserve(ts.size());
  for (const NamedTensor& t : ts) out.push_back({prefix + t.name, t.tensor});
  return out;
}

// Keeps the metrics written up to the checkpoint: step lines up to its step, epoch lines of finished epochs.
void truncate_metrics(const std::string& path, int64_t step, int64_t epochs_done) {
  std::ifstream in(path);
  if (!in) return;
  std::string line, kept;
  while (std::getline(in, line)) {
    if (line.empty()) continue;
    nlohmann::json j;
    try {
      j = nlohmann::json::parse(line);
    } catch (const nlohmann::json::exception&) {
      break;  // a line cut short by the interruption, and everything after it
    }
    const bool keep = j.value("kind", "") == "epoch" ? j.value("epoch", int64_t(0)) < epochs_done
                                                     : j.value("step", int64_t(0)) <= step;
    if (keep) kept += line + "\n";
  }
  in.close();
  const std::string tmp = path + ".tmp";
  {
    std::ofstream out(tmp, std::ios::trunc);
    out << kept;
    if (!out) throw std::runtime_error(tmp + ": cannot write");
  }
  fs::rename(tmp, path);
}

struct Position {
  int64_t epoch = 0, batch = 0, step = 0;
  double best = INFINITY;
  int64_t best_epoch = -1, since_best = 0;
  bool done = false;
  std::string stop_reason;
  std::map<std::string, double> sums;  // running sums of the step terms over the current epoch
  int64_t sum_count = 0;

  nlohmann::json json() const {
    return {{"epoch", epoch},
            {"batch", batch},
            {"step", step},
            {"best_objective", std::isfinite(best) ? nlohmann::json(best) : nlohmann::json(nullptr)},
            {"best_epoch", best_epoch},
            {"epochs_since_best", since_best},
            {"done", done},
            {"stop_reason", stop_reason},
            {"epoch_sums", sums},
            {"epoch_sum_count", sum_count}};
  }
  static Position from(const nlohmann::json& j, const std::string& where) {
    Position p;
    try {
      p.epoch = j.at("epoch"), p.batch = j.at("batch"), p.step = j.at("step");
      p.best = j.at("best_objective").is_null() ? INFINITY : double(j.at("best_objective"));
      p.best_epoch = j.at("best_epoch"), p.since_best = j.at("epochs_since_best"), p.done = j.at("done");
      p.stop_reason = j.at("stop_reason");
      p.sums = j.at("epoch_sums").get<std::map<std::string, double>>();
      p.sum_count = j.at("epoch_sum_count");
    } catch (const nlohmann::json::exception& e) {
      throw std::runtime_error(where + ": malformed loop position: " + e.what());
    }
    return p;
  }
};

// Fault injection for the resume test: WMVS_FAULT_KILL_AFTER_STEP=N kills the process (SIGKILL, as an OOM
// kill or a power cut would) right after optimizer step N, before anything else is written.
int64_t kill_after_step() {
  const char* v = std::getenv("WMVS_FAULT_KILL_AFTER_STEP");
  return v ? std::atoll(v) : -1;
}

}  // namespace

TrainResult run_training(TrainingTask& task, const TrainerOptions& o) {
  fs::create_directories(o.run_dir);
  const std::string ckpt_path = (fs::path(o.run_dir) / "checkpoint.safetensors").string();
  const std::string best_path = (fs::path(o.run_dir) / "best.safetensors").string();
  const std::string metrics_path = (fs::path(o.run_dir) / "metrics.jsonl").string();
  nn::Module& model = task.trained_module();
  const std::vector<ParamRef> params = model.param_refs();
  AdamW opt(params,
            AdamWOptions{o.optim.lr, o.optim.beta1, o.optim.beta2, o.optim.eps, o.optim.weight_decay});

  Position pos;
  if (fs::exists(ckpt_path)) {
    if (!o.resume)
      throw std::runtime_error(ckpt_path +
                               " exists: pass --resume to continue that run, or choose another --out");
    const SafetensorsFile f = load_safetensors(ckpt_path);
    const CheckpointMeta meta = read_checkpoint_meta(f.metadata, ckpt_path);
    if (meta.stage != o.stage)
      throw std::runtime_error(ckpt_path + ": a " + meta.stage + " checkpoint, this is a " + o.stage +
                               " run");
    if (meta.config != o.config)
      throw std::runtime_error(ckpt_path +
                               ": the run was started with a different config; resume it with the "
                               "config it stored, or start a new run in another --out");
    check_fingerprint(meta.fingerprint, o.fingerprint, ckpt_path);
    load_into(f, prefixed(model.state_dict(), "model."), false, ckpt_path);
    std::vector<NamedTensor> state;
    for (const NamedTensor& t : f.tensors)
      if (t.name.rfind("optim.", 0) == 0) state.push_back({t.name.substr(6), t.tensor});
    opt.load_state(state);
    pos = Position::from(meta.position, ckpt_path);
    truncate_metrics(metrics_path, pos.step, pos.epoch);
  } else if (fs::exists(metrics_path)) {
    fs::remove(metrics_path);  // a run that never reached its first checkpoint starts over
  }

  TrainResult result;
  auto finish = [&]() {
    result.steps = pos.step, result.epochs = pos.epoch, result.best_epoch = pos.best_epoch;
    result.best_objective = pos.best;
    result.stop_reason = pos.stop_reason;
    result.early_stopped = pos.stop_reason == "early_stopping";
    return result;
  };
  if (pos.done) {
    result.already_done = true;
    return finish();
  }

  const int64_t nb = task.batches_per_epoch();
  const int64_t total_steps = o.loop.max_epochs * nb;
  const WarmupCosineSchedule schedule(o.optim.lr, std::min(o.optim.warmup_steps, total_steps), total_steps,
                                      o.optim.min_lr);
  auto save_checkpoint = [&]() {
    std::vector<NamedTensor> tensors = prefixed(model.state_dict(), "model.");
    for (NamedTensor& t : opt.state()) tensors.push_back({"optim." + t.name, t.tensor});
    save_safetensors(ckpt_path, tensors, checkpoint_metadata(o.stage, o.config, o.fingerprint, pos.json()));
  };
  std::ofstream metrics(metrics_path, std::ios::app);
  if (!metrics) throw std::runtime_error(metrics_path + ": cannot open for writing");
  auto log = [&](const nlohmann::json& j) {
    metrics << j.dump() << "\n";
    metrics.flush();
  };
  const int64_t kill_at = kill_after_step();
  Progress progress(o.stage, total_steps, "step");
  char note[256] = "";

  while (pos.epoch < o.loop.max_epochs) {
    while (pos.batch < nb) {
      opt.zero_grad();
      Scalars terms;
      const Tensor loss = task.loss(pos.epoch, pos.batch, terms);
      const double loss_value = loss.item();
      if (!std::isfinite(loss_value))
        throw std::runtime_error("non-finite loss at step " + std::to_string(pos.step) + " (epoch " +
                                 std::to_string(pos.epoch) + ", batch " + std::to_string(pos.batch) + ")");
      loss.backward();
      const double grad_norm = clip_grad_norm(params, o.optim.clip_norm > 0 ? o.optim.clip_norm : INFINITY);
      if (!std::isfinite(grad_norm))
        throw std::runtime_error("non-finite gradient at step " + std::to_string(pos.step));
      const double lr = schedule.lr_at(pos.step);
      opt.set_lr(lr);
      opt.step();
      ++pos.step, ++pos.batch;  // a checkpoint from here on resumes after this batch
      nlohmann::json line = {{"kind", "step"}, {"epoch", pos.epoch}, {"step", pos.step},
                             {"lr", lr},       {"loss", loss_value}, {"grad_norm", grad_norm}};
      pos.sums["loss"] += loss_value;
      for (const auto& [name, value] : terms) {
        line[name] = value;
        pos.sums[name] += value;
      }
      ++pos.sum_count;
      log(line);
      if (pos.step == kill_at) std::raise(SIGKILL);
      if (o.show_progress) progress.update(pos.step, note);
      const bool interrupted = o.stop && o.stop->load();
      const bool step_limit = o.loop.max_steps > 0 && pos.step >= o.loop.max_steps;
      if (step_limit) pos.done = true, pos.stop_reason = "max_steps";
      if (interrupted || step_limit || pos.step % o.loop.checkpoint_every_steps == 0) save_checkpoint();
      if (interrupted || step_limit) {
        result.interrupted = interrupted;
        if (o.show_progress) progress.finish(interrupted ? "interrupted" : "step limit reached");
        return finish();
      }
    }
    Scalars val;
    const double objective = task.validate(val);
    if (!std::isfinite(objective))
      throw std::runtime_error("non-finite validation objective after epoch " + std::to_string(pos.epoch));
    const bool improved = objective < pos.best;
    if (improved) {
      pos.best = objective, pos.best_epoch = pos.epoch, pos.since_best = 0;
      nlohmann::json at = {{"epoch", pos.epoch}, {"step", pos.step}, {"objective", objective}};
      model.save(best_path, checkpoint_metadata(o.stage, o.config, o.fingerprint, at));
    } else {
      ++pos.since_best;
    }
    nlohmann::json line = {{"kind", "epoch"},
                           {"epoch", pos.epoch},
                           {"step", pos.step},
                           {"val_objective", objective},
                           {"improved", improved}};
    for (const auto& [name, sum] : pos.sums)
      line["train_" + name] = sum / double(std::max<int64_t>(1, pos.sum_count));
    for (const auto& [name, value] : val) line["val_" + name] = value;
    log(line);
    std::snprintf(note, sizeof note, "epoch %lld  train %.4f  val %.4f  best %.4f @%lld",
                  (long long)pos.epoch + 1, pos.sums["loss"] / double(std::max<int64_t>(1, pos.sum_count)),
                  objective, pos.best, (long long)pos.best_epoch + 1);
    pos.sums.clear(), pos.sum_count = 0, pos.batch = 0;
    ++pos.epoch;
    if (pos.epoch == o.loop.max_epochs) {
      pos.done = true, pos.stop_reason = "max_epochs";
    } else if (pos.since_best >= o.loop.patience) {
      pos.done = true, pos.stop_reason = "early_stopping";
    }
    save_checkpoint();
    if (pos.done) break;
  }
  if (o.show_progress) progress.finish(note);
  return finish();
}

}  // namespace wm::train
