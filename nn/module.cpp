#include "nn/module.h"

#include <stdexcept>

namespace wm::nn {

void Module::check_name(const std::string& name) const {
  if (name.empty() || name.find('.') != std::string::npos)
    throw std::invalid_argument("Module: invalid name '" + name + "' (non-empty, no dots)");
  for (auto& [n, _] : params_)
    if (n == name) throw std::invalid_argument("Module: name '" + name + "' registered twice");
  for (auto& [n, _] : buffers_)
    if (n == name) throw std::invalid_argument("Module: name '" + name + "' registered twice");
  for (auto& [n, _] : children_)
    if (n == name) throw std::invalid_argument("Module: name '" + name + "' registered twice");
}

Tensor Module::register_parameter(const std::string& name, Tensor t) {
  check_name(name);
  if (!t.is_leaf()) throw std::invalid_argument("Module: parameter '" + name + "' must be a leaf tensor");
  t.set_requires_grad(true);
  params_.emplace_back(name, t);
  return t;
}

Tensor Module::register_buffer(const std::string& name, Tensor t) {
  check_name(name);
  buffers_.emplace_back(name, t.detach());
  return buffers_.back().second;
}

void Module::collect(const std::string& prefix, bool params, bool buffers,
                     std::vector<NamedTensor>& out) const {
  if (params)
    for (auto& [n, t] : params_) out.push_back({prefix + n, t});
  if (buffers)
    for (auto& [n, t] : buffers_) out.push_back({prefix + n, t});
  for (auto& [n, m] : children_) m->collect(prefix + n + ".", params, buffers, out);
}

std::vector<NamedTensor> Module::named_parameters() const {
  std::vector<NamedTensor> out;
  collect("", true, false, out);
  return out;
}

std::vector<Tensor> Module::parameters() const {
  std::vector<Tensor> out;
  for (auto& nt : named_parameters()) out.push_back(nt.tensor);
  return out;
}

std::vector<ParamRef> Module::param_refs() const {
  std::vector<ParamRef> out;
  for (auto& nt : named_parameters()) out.push_back({nt.name, nt.tensor});
  return out;
}

std::vector<NamedTensor> Module::named_buffers() const {
  std::vector<NamedTensor> out;
  collect("", false, true, out);
  return out;
}

std::vector<NamedTensor> Module::state_dict() const {
  std::vector<NamedTensor> out;
  collect("", true, true, out);
  return out;
}

void Module::load_state_dict(const SafetensorsFile& file, bool strict) {
  load_into(file, state_dict(), strict, file.path);
}

void Module::save(const std::string& path, const std::map<std::string, std::string>& metadata) const {
  save_safetensors(path, state_dict(), metadata);
}

void Module::load(const std::string& path, bool strict) { load_state_dict(load_safetensors(path), strict); }

int64_t Module::num_parameters() const {
  int64_t n = 0;
  for (auto& nt : named_parameters()) n += nt.tensor.numel();
  return n;
}

void Module::train(bool on) {
  training_ = on;
  for (auto& [_, m] : children_) m->train(on);
}

void Module::to(DType dtype) {
  for (auto& nt : state_dict()) {
    Tensor& t = nt.tensor;
    if (t.dtype() == dtype) continue;
    Tensor converted = Tensor::empty(t.shape(), dtype);
    converted.copy_(t);
    TensorImpl* impl = t.impl();
    impl->storage = converted.impl()->storage;
    impl->offset = 0;
    impl->strides = converted.strides();
    impl->dtype = dtype;
    impl->grad.reset();
  }
}

void Module::zero_grad() {
  for (auto& nt : named_parameters()) nt.tensor.clear_grad();
}

void Module::freeze() {
  for (auto& [_, t] : params_) t.set_requires_grad(false), t.clear_grad();
  for (auto& [_, m] : children_) m->freeze();
}

}  // namespace wm::nn
