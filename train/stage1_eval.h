#pragma once
// Stage 1 evaluation on one split (issue 5): next-latent fit, the error head on the current and on the
// predicted next step against two baselines, and whether the learned error orders progress like the
// labels do. All errors are in σ units and over the frames whose labels are valid.
#include <string>

#include <nlohmann/json.hpp>

#include "nn/world_model.h"
#include "train/stage1_loss.h"
#include "train/windows.h"

namespace wm::train {

// The "predict the mean" baseline's prediction: the mean valid label (σ units) of the listed trajectories,
// read without their adapter inputs.
std::array<float, 4> mean_label(const data::FeatureDatasetReader& reader,
                                const std::vector<int64_t>& indices);

// `mean` is the "predict the mean" baseline (the training split's mean_label).
nlohmann::json evaluate_stage1(const nn::WorldModel& model, const TrajectorySet& split,
                               const std::array<float, 4>& mean, const Stage1LossConfig& loss, int64_t batch);
std::string stage1_report_markdown(const nlohmann::json& report);

}  // namespace wm::train
