#pragma once
// Module: a tree of named parameters (trainable leaves) and buffers (fixed tensors saved with the
// weights). Checkpoints address tensors by their dotted path ("encoder.layers.3.attn.qkv.weight"),
// never by position.
#include <memory>
#include <string>
#include <utility>
#include <vector>

#include "core/optim.h"
#include "core/safetensors.h"
#include "core/tensor.h"

namespace wm::nn {

class Module {
 public:
  virtual ~Module() = default;
  Module() = default;
  Module(const Module&) = delete;
  Module& operator=(const Module&) = delete;

  // Every trainable parameter of this module and its children, with dotted names, in registration order.
  std::vector<NamedTensor> named_parameters() const;
  std::vector<Tensor> parameters() const;
  // The same list in the optimizer's form.
  std::vector<ParamRef> param_refs() const;
  std::vector<NamedTensor> named_buffers() const;
  // Parameters and buffers: what a checkpoint holds.
  std::vector<NamedTensor> state_dict() const;
  // Copies tensors in by name, checking shapes and dtypes; strict rejects unexpected names too.
  void load_state_dict(const SafetensorsFile& file, bool strict = true);
  void save(const std::string& path, const std::map<std::string, std::string>& metadata = {}) const;
  void load(const std::string& path, bool strict = true);

  int64_t num_parameters() const;
  void train(bool on = true);
  void eval() { train(false); }
  bool is_training() const { return training_; }
  // Converts every parameter and buffer in place (handles held by the module stay valid).
  void to(DType dtype);
  // Sets every parameter's gradient to undefined.
  void zero_grad();
  // Stops gradients from reaching the parameters (requires_grad off), e.g. a frozen world model.
  void freeze();

 protected:
  Tensor register_parameter(const std::string& name, Tensor t);
  Tensor register_buffer(const std::string& name, Tensor t);
  template <class M>
  std::shared_ptr<M> register_module(const std::string& name, std::shared_ptr<M> m) {
    check_name(name);
    children_.emplace_back(name, m);
    return m;
  }

 private:
  void check_name(const std::string& name) const;
  void collect(const std::string& prefix, bool params, bool buffers, std::vector<NamedTensor>& out) const;
  std::vector<std::pair<std::string, Tensor>> params_, buffers_;
  std::vector<std::pair<std::string, std::shared_ptr<Module>>> children_;
  bool training_ = true;
};

}  // namespace wm::nn
