#pragma once
// The immutable runtime model: the exported world model and policy (deploy/runtime/model_file.h) as plain
// float arrays, run by the forward-only kernels of nn/inference. No Tensor, no tape: the runtime links none.
// Every forward writes only into an InferenceWorkspace allocated once per model, so a control cycle makes no
// heap allocation; one workspace serves one thread.
#include <cstdint>
#include <string>
#include <vector>

#include "deploy/perception/channel_map.h"
#include "deploy/runtime/model_file.h"
#include "nn/inference/packed_linear.h"

namespace wm::deploy {

using FrozenLinear = nn::inference::PackedLinear;  // weights repacked at load for 1–14-row products
struct FrozenConv {
  const float* w = nullptr;  // (out, in/groups, k, k)
  const float* b = nullptr;  // (out)
  int64_t in = 0, out = 0;
};
struct FrozenNorm {
  const float* w = nullptr;
  const float* b = nullptr;
};
struct FrozenBlock {  // pre-norm Transformer layer
  FrozenNorm norm1, norm2;
  FrozenLinear qkv, out, ff1, ff2;
};
struct FrozenStack {
  std::vector<FrozenBlock> blocks;
  int heads = 1;
  bool causal = false;
};
struct FrozenProprio {  // nn::ProprioNorm's buffers
  const float *q_mean = nullptr, *q_scale = nullptr, *action_scale = nullptr, *dt_mean = nullptr,
              *dt_scale = nullptr;
};

class FrozenModel;

class InferenceWorkspace {
 public:
  explicit InferenceWorkspace(const FrozenModel& model);

 private:
  friend class FrozenModel;
  std::vector<float> ping, pong;                   // adapter stages (C·S·S)
  std::vector<float> pooled, anchor;               // adapter anchor branch
  std::vector<float> moments;                      // the mask's shape summary (nn::MaskMoments)
  std::vector<float> x, h, qkv, attn, ff, scores;  // Transformer stacks (tokens × width)
  std::vector<float> tokens;                       // token inputs (tokens × token_in)
  std::vector<float> mlp_in, mlp_a, mlp_b;         // heads
};

class FrozenModel {
 public:
  // Loads and checks `path`: format and version, checksum, every tensor's name, dtype and shape against the
  // configs in the metadata (missing and unexpected tensors too). Errors name the file and what is wrong.
  explicit FrozenModel(const std::string& path);
  FrozenModel(const FrozenModel&) = delete;
  FrozenModel& operator=(const FrozenModel&) = delete;

  const ModelInfo& info() const { return info_; }
  const ChannelMap& channel_map() const { return channel_map_; }
  const std::string& checksum() const { return checksum_; }
  int64_t latent() const { return info_.world_model.latent; }
  int64_t tokens() const { return info_.world_model.tokens(); }  // h + 1
  int64_t q_dim() const { return info_.world_model.q_dim; }
  int64_t action_dim() const { return info_.world_model.action_dim; }
  int64_t error_dim() const { return info_.world_model.error_dim; }
  int64_t input_floats() const;  // C·S·S of one adapter input

  // input (C,S,S) -> v (D)
  void adapt(const float* input, float* v, InferenceWorkspace& ws) const;
  // v (L,D), q (L,q_dim), a_prev (L,action_dim) rad/s, dt (L) s, oldest first, 1 ≤ L ≤ h+1 -> z (D)
  void encode(const float* v, const float* q, const float* a_prev, const float* dt, int64_t L, float* z,
              InferenceWorkspace& ws) const;
  // v_g (D) -> z_g (D)
  void encode_goal(const float* v_g, float* z_g, InferenceWorkspace& ws) const;
  // z, z_g (D) -> ê (error_dim), in σ units
  void predict_error(const float* z, const float* z_g, float* e, InferenceWorkspace& ws) const;
  // z (D), q (q_dim), dq_dt (action_dim) rad, dt s -> ẑ_next (D)
  void predict_next(const float* z, const float* q, const float* dq_dt, float dt, float* z_next,
                    InferenceWorkspace& ws) const;
  // z, z_g (D), q_hist (h+1, q_dim) oldest first -> q̇ (action_dim) rad/s
  void act(const float* z, const float* z_g, const float* q_hist, float* action,
           InferenceWorkspace& ws) const;

 private:
  friend class InferenceWorkspace;
  // x (L,D) through `stack`; on return row `keep` of x holds the final hidden state (other rows are
  // stale after the last layer, which computes only that row).
  void run_stack(const FrozenStack& stack, float* x, int64_t L, int64_t keep, InferenceWorkspace& ws) const;
  // MLP with GELU between layers: in (dims[0]) -> out; a, b scratch.
  void run_mlp(const std::vector<FrozenLinear>& layers, const float* in, float* out,
               InferenceWorkspace& ws) const;
  void encode_tokens(int64_t L, float* z, InferenceWorkspace& ws) const;

  ModelInfo info_;
  std::string checksum_;
  ChannelMap channel_map_;
  std::vector<float> arena_;  // every weight, 64-byte aligned slices
  // adapter
  FrozenLinear anchor_proj_;         // (C·pool², D), applied as x · A
  std::vector<FrozenConv> dw_, pw_;  // dw: (C,1,3,3)
  std::vector<FrozenNorm> gn_;
  FrozenLinear adapter_proj_;
  FrozenNorm adapter_norm_;
  FrozenLinear adapter_moments_;  // (7 -> D), bound only with mask_moments
  // encoder
  FrozenProprio enc_proprio_, dyn_proprio_, pol_proprio_;
  FrozenLinear tok_;
  const float* enc_pos_ = nullptr;  // (h+1, D)
  FrozenStack enc_stack_;
  FrozenNorm enc_norm_;
  std::vector<FrozenLinear> dyn_mlp_, err_mlp_;
  // policy
  FrozenLinear p_z_, p_g_, p_e_, p_q_, head_;
  const float* pol_pos_ = nullptr;  // (3 + h+1, D)
  FrozenStack pol_stack_;
  FrozenNorm pol_norm_;
  int64_t max_tokens_ = 0, max_width_ = 0, adapter_floats_ = 0, mlp_width_ = 0;
};

}  // namespace wm::deploy
