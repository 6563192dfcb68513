#pragma once
// Strict reading of JSON configuration. Every key a reader takes is recorded; finish() then refuses any
// key that nobody read (a typo must not silently fall back to a default). Errors name the file and the
// dotted key path: "configs/collect/tiny.json: 'scene.camera.fx': expected a number, got \"abc\"".
#include <cstdint>
#include <optional>
#include <set>
#include <string>
#include <vector>

#include <nlohmann/json.hpp>

namespace wm {

class ConfigError : public std::runtime_error {
 public:
  using std::runtime_error::runtime_error;
};

class ConfigReader {
 public:
  // `where` names the source in errors (a file path); `prefix` is the dotted path of this object.
  ConfigReader(nlohmann::json object, std::string where, std::string prefix = "");
  static ConfigReader from_file(const std::string& path);
  static ConfigReader from_string(const std::string& text, const std::string& where);

  bool has(const std::string& key) const;
  double number(const std::string& key, std::optional<double> fallback = std::nullopt);
  // A number that must lie in [lo, hi]; the error names the key and the allowed range.
  double number_in(const std::string& key, double lo, double hi,
                   std::optional<double> fallback = std::nullopt);
  int64_t integer(const std::string& key, std::optional<int64_t> fallback = std::nullopt);
  int64_t integer_in(const std::string& key, int64_t lo, int64_t hi,
                     std::optional<int64_t> fallback = std::nullopt);
  bool boolean(const std::string& key, std::optional<bool> fallback = std::nullopt);
  std::string string(const std::string& key, std::optional<std::string> fallback = std::nullopt);
  // One of `choices`.
  std::string choice(const std::string& key, const std::vector<std::string>& choices,
                     std::optional<std::string> fallback = std::nullopt);
  // An array of numbers; `size` >= 0 requires exactly that many.
  std::vector<double> numbers(const std::string& key, int size = -1,
                              std::optional<std::vector<double>> fallback = std::nullopt);
  // A nested object (empty when absent and `optional`). It records its own keys: call finish() on it too.
  ConfigReader child(const std::string& key, bool optional = false);

  // Throws ConfigError naming every key of this object that was never read.
  void finish() const;

  const std::string& where() const { return where_; }
  std::string path(const std::string& key) const { return prefix_.empty() ? key : prefix_ + "." + key; }
  [[noreturn]] void fail(const std::string& key, const std::string& message) const;

 private:
  const nlohmann::json* find(const std::string& key);
  nlohmann::json object_;
  std::string where_, prefix_;
  std::set<std::string> used_;
};

}  // namespace wm
