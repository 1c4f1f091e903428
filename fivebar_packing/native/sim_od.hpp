// The simulated drive's object dictionary (sim.cpp): entries from the EDS (drives/sim_od.py),
// their values by size and signedness, and the little-endian codec of SDO and PDO data.
#pragma once

#include <algorithm>
#include <cstdint>
#include <utility>
#include <vector>

#include "sim.hpp"

namespace fivebar::sim_od {

// A raw value normalised to an object's size and signedness (what a decode of its bytes gives).
inline int64_t normalise(uint64_t raw, int size, bool is_signed) {
  if (size >= 8) return static_cast<int64_t>(raw);
  const int bits = 8 * size;
  const uint64_t mask = (uint64_t{1} << bits) - 1;
  raw &= mask;
  if (is_signed && (raw >> (bits - 1)) & 1) return static_cast<int64_t>(raw) - static_cast<int64_t>(mask) - 1;
  return static_cast<int64_t>(raw);
}

inline uint64_t decode_le(const uint8_t* p, int n) {
  uint64_t v = 0;
  for (int i = n - 1; i >= 0; --i) v = (v << 8) | p[i];
  return v;
}

inline void encode_le(uint8_t* p, int n, int64_t value) {
  uint64_t v = static_cast<uint64_t>(value);
  for (int i = 0; i < n; ++i) {
    p[i] = static_cast<uint8_t>(v & 0xFF);
    v >>= 8;
  }
}

struct Obj {
  OdEntry e;
  int64_t value = 0;
};

class Od {
 public:
  void load(const std::vector<OdEntry>& entries, int node_id) {
    objs_.clear();
    objs_.reserve(entries.size());
    for (const OdEntry& src : entries) {
      OdEntry e = src;
      if (e.size != 1 && e.size != 2 && e.size != 4 && e.size != 8) e.size = 4;
      // A default of "$NODEID+base" read without a node id is the bare base: the COB-IDs of the
      // predefined connection set (EMCY 0x1014, PDO communication records sub 1) get this node's
      // id added when their node-id bits are empty.
      const bool cob = (e.index == 0x1014 && e.subindex == 0) ||
                       (((e.index >= 0x1400 && e.index < 0x1600) || (e.index >= 0x1800 && e.index < 0x1A00)) &&
                        e.subindex == 1);
      e.value = normalise(static_cast<uint64_t>(e.value), e.size, e.is_signed);
      if (cob && (e.value & 0x7F) == 0) e.value |= node_id & 0x7F;
      objs_.push_back(Obj{e, e.value});
    }
    std::sort(objs_.begin(), objs_.end(), [](const Obj& a, const Obj& b) {
      return a.e.index != b.e.index ? a.e.index < b.e.index : a.e.subindex < b.e.subindex;
    });
    objs_.erase(std::unique(objs_.begin(), objs_.end(),
                            [](const Obj& a, const Obj& b) { return a.e.index == b.e.index && a.e.subindex == b.e.subindex; }),
                objs_.end());
  }
  void reset() {
    for (Obj& o : objs_) o.value = o.e.value;
  }
  Obj* find(uint16_t index, uint8_t sub) {
    auto it = lower(index, sub);
    return (it != objs_.end() && it->e.index == index && it->e.subindex == sub) ? &*it : nullptr;
  }
  bool has_index(uint16_t index) {
    auto it = lower(index, 0);
    return it != objs_.end() && it->e.index == index;
  }
  int64_t get(uint16_t index, uint8_t sub, int64_t fallback = 0) {
    const Obj* o = find(index, sub);
    return o ? o->value : fallback;
  }
  void set(uint16_t index, uint8_t sub, int64_t raw) {
    if (Obj* o = find(index, sub)) o->value = normalise(static_cast<uint64_t>(raw), o->e.size, o->e.is_signed);
  }

 private:
  std::vector<Obj>::iterator lower(uint16_t index, uint8_t sub) {
    return std::lower_bound(objs_.begin(), objs_.end(), std::make_pair(index, sub), [](const Obj& o, const std::pair<uint16_t, uint8_t>& k) {
      return o.e.index != k.first ? o.e.index < k.first : o.e.subindex < k.second;
    });
  }
  std::vector<Obj> objs_;
};

}  // namespace fivebar::sim_od
