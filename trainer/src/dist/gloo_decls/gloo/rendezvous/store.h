// Why this folder exists: PyPI's torch wheel ships the headers of c10d (ProcessGroupGloo.hpp
// among them) but not those of Gloo, which ProcessGroupGloo.hpp includes. Every Gloo type that
// header names is held by pointer (std::shared_ptr / std::unique_ptr), so the layout of
// c10d::ProcessGroupGloo does not depend on Gloo's definitions, and mcrl's shim never touches a
// Gloo object: it constructs the process group through libtorch's own (compiled) constructor
// and calls its collectives through c10d::Backend's virtual functions. These files declare just
// enough for the header to parse. The one class defined here, the base of the header's inline
// GlooStore adapter, carries the four virtual functions that adapter overrides; the shim never
// constructs a GlooStore (libtorch does, with the real Gloo), so no code uses this definition.
#pragma once
#include <chrono>
#include <string>
#include <vector>

namespace gloo {
namespace rendezvous {
class Store {
 public:
  virtual ~Store() = default;
  virtual void set(const std::string& key, const std::vector<char>& data) = 0;
  virtual std::vector<char> get(const std::string& key) = 0;
  virtual void wait(const std::vector<std::string>& keys) = 0;
  virtual void wait(
      const std::vector<std::string>& keys,
      const std::chrono::milliseconds& timeout) = 0;
};
}  // namespace rendezvous
}  // namespace gloo
