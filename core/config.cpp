#include "core/config.h"

#include <fstream>
#include <sstream>

namespace wm {

ConfigReader::ConfigReader(nlohmann::json object, std::string where, std::string prefix)
    : object_(std::move(object)), where_(std::move(where)), prefix_(std::move(prefix)) {
  if (!object_.is_object())
    throw ConfigError(where_ + ": " + (prefix_.empty() ? std::string("the top level") : "'" + prefix_ + "'") +
                      " must be a JSON object");
}

ConfigReader ConfigReader::from_file(const std::string& path) {
  std::ifstream in(path);
  if (!in) throw ConfigError(path + ": cannot open config file");
  std::stringstream ss;
  ss << in.rdbuf();
  return from_string(ss.str(), path);
}

ConfigReader ConfigReader::from_string(const std::string& text, const std::string& where) {
  nlohmann::json j;
  try {
    j = nlohmann::json::parse(text);
  } catch (const nlohmann::json::parse_error& e) {
    throw ConfigError(where + ": malformed JSON: " + e.what());
  }
  return ConfigReader(std::move(j), where);
}

void ConfigReader::fail(const std::string& key, const std::string& message) const {
  throw ConfigError(where_ + ": '" + path(key) + "': " + message);
}

bool ConfigReader::has(const std::string& key) const { return object_.contains(key); }

const nlohmann::json* ConfigReader::find(const std::string& key) {
  used_.insert(key);
  auto it = object_.find(key);
  return it == object_.end() ? nullptr : &*it;
}

double ConfigReader::number(const std::string& key, std::optional<double> fallback) {
  const nlohmann::json* v = find(key);
  if (!v) {
    if (!fallback) fail(key, "missing (a number is required)");
    return *fallback;
  }
  if (!v->is_number()) fail(key, "expected a number, got " + v->dump());
  return v->get<double>();
}

double ConfigReader::number_in(const std::string& key, double lo, double hi, std::optional<double> fallback) {
  double x = number(key, fallback);
  if (!(x >= lo && x <= hi))
    fail(key, std::to_string(x) + " is outside the allowed range [" + std::to_string(lo) + ", " +
                  std::to_string(hi) + "]");
  return x;
}

int64_t ConfigReader::integer(const std::string& key, std::optional<int64_t> fallback) {
  const nlohmann::json* v = find(key);
  if (!v) {
    if (!fallback) fail(key, "missing (an integer is required)");
    return *fallback;
  }
  if (!v->is_number_integer()) fail(key, "expected an integer, got " + v->dump());
  return v->get<int64_t>();
}

int64_t ConfigReader::integer_in(const std::string& key, int64_t lo, int64_t hi,
                                 std::optional<int64_t> fallback) {
  int64_t x = integer(key, fallback);
  if (x < lo || x > hi)
    fail(key, std::to_string(x) + " is outside the allowed range [" + std::to_string(lo) + ", " +
                  std::to_string(hi) + "]");
  return x;
}

bool ConfigReader::boolean(const std::string& key, std::optional<bool> fallback) {
  const nlohmann::json* v = find(key);
  if (!v) {
    if (!fallback) fail(key, "missing (true or false is required)");
    return *fallback;
  }
  if (!v->is_boolean()) fail(key, "expected true or false, got " + v->dump());
  return v->get<bool>();
}

std::string ConfigReader::string(const std::string& key, std::optional<std::string> fallback) {
  const nlohmann::json* v = find(key);
  if (!v) {
    if (!fallback) fail(key, "missing (a string is required)");
    return *fallback;
  }
  if (!v->is_string()) fail(key, "expected a string, got " + v->dump());
  return v->get<std::string>();
}

std::string ConfigReader::choice(const std::string& key, const std::vector<std::string>& choices,
                                 std::optional<std::string> fallback) {
  std::string s = string(key, fallback);
  for (const auto& c : choices)
    if (c == s) return s;
  std::string list;
  for (const auto& c : choices) list += (list.empty() ? "" : ", ") + c;
  fail(key, "\"" + s + "\" is not one of: " + list);
}

std::vector<double> ConfigReader::numbers(const std::string& key, int size,
                                          std::optional<std::vector<double>> fallback) {
  const nlohmann::json* v = find(key);
  if (!v) {
    if (!fallback) fail(key, "missing (an array of numbers is required)");
    return *fallback;
  }
  if (!v->is_array()) fail(key, "expected an array of numbers, got " + v->dump());
  std::vector<double> out;
  for (const auto& e : *v) {
    if (!e.is_number()) fail(key, "expected an array of numbers, found element " + e.dump());
    out.push_back(e.get<double>());
  }
  if (size >= 0 && int(out.size()) != size)
    fail(key, "expected " + std::to_string(size) + " numbers, got " + std::to_string(out.size()));
  return out;
}

ConfigReader ConfigReader::child(const std::string& key, bool optional) {
  const nlohmann::json* v = find(key);
  if (!v) {
    if (!optional) fail(key, "missing (an object is required)");
    return ConfigReader(nlohmann::json::object(), where_, path(key));
  }
  if (!v->is_object()) fail(key, "expected an object, got " + v->dump());
  return ConfigReader(*v, where_, path(key));
}

void ConfigReader::finish() const {
  std::vector<std::string> unknown;
  for (auto it = object_.begin(); it != object_.end(); ++it)
    if (!used_.count(it.key())) unknown.push_back(path(it.key()));
  if (!unknown.empty()) {
    std::string list;
    for (const auto& k : unknown) list += (list.empty() ? "'" : ", '") + k + "'";
    throw ConfigError(where_ + ": unknown key" + (unknown.size() > 1 ? "s " : " ") + list);
  }
}

}  // namespace wm
