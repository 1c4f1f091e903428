// Frames through the core: each received frame decoded into the snapshot (feedback, heartbeats,
// EMCY) or handed to Python; each sent frame counted and logged, a failed send raised as a fault.
#include <algorithm>

#include "core_impl.hpp"

namespace fivebar {

void emcy_text(uint16_t code, char* out, size_t n) {
  // canopen.emcy.EmcyError.DESCRIPTIONS, first match wins.
  static constexpr struct { uint16_t code, mask; const char* desc; } table[] = {
      {0x0000, 0xFF00, "Error Reset / No Error"}, {0x1000, 0xFF00, "Generic Error"},
      {0x2000, 0xF000, "Current"},                {0x3000, 0xF000, "Voltage"},
      {0x4000, 0xF000, "Temperature"},            {0x5000, 0xFF00, "Device Hardware"},
      {0x6000, 0xF000, "Device Software"},        {0x7000, 0xFF00, "Additional Modules"},
      {0x8000, 0xF000, "Monitoring"},             {0x9000, 0xFF00, "External Error"},
      {0xF000, 0xFF00, "Additional Functions"},   {0xFF00, 0xFF00, "Device Specific"},
  };
  for (const auto& e : table) {
    if ((code & e.mask) == e.code) {
      fmt(out, n, "0x%04X %s", code, e.desc);
      return;
    }
  }
  fmt(out, n, "0x%04X", code);
}

void Core::Impl::count(const Frame& f) {
  ++snap.frames;
  snap.bits += static_cast<uint64_t>(frame_bits(std::min<int>(f.len, 8)));
}

void Core::Impl::to_log(const Frame& f) {
  if (!mail.log.push(f)) {
    ++snap.log_dropped;
    mail.log_lost.fetch_add(1, std::memory_order_relaxed);
  }
}

void Core::Impl::to_python(const Frame& f) {
  if (!mail.rx.push(f)) ++snap.rx_dropped;
  mail.event_due = true;
}

void Core::Impl::bad_frame(const char* why) {
  ++snap.bad_frames;
  fmt(snap.last_bad_frame, sizeof snap.last_bad_frame, "%s", why);
}

bool Core::Impl::send(int64_t now, uint32_t id, const uint8_t* data, uint8_t len, uint8_t flags) {
  Frame f;
  f.t_ns = now;
  f.id = id;
  f.len = len;
  f.flags = static_cast<uint8_t>(flags & ~FLAG_TX);
  std::memcpy(f.data, data, std::min<size_t>(len, 8));
  if (!bus.send(f)) {
    char r[256];
    fmt(r, sizeof r, "CAN send failure: %s", bus.error());
    raise(r);
    return false;
  }
  f.flags |= FLAG_TX;
  to_log(f);
  count(f);
  return true;
}

int Core::Impl::axis_of_node(uint32_t node) const {
  for (int i = 0; i < N_AXES; ++i)
    if (static_cast<uint32_t>(cfg.axes[i].node_id) == node) return i;
  return -1;
}

void Core::Impl::on_frame(Frame& f, int64_t now) {
  f.t_ns = now;
  f.flags = static_cast<uint8_t>(f.flags & ~FLAG_TX);
  if (f.len > 8) f.len = 8;
  to_log(f);
  count(f);
  char r[256], w[64];
  if (f.flags & FLAG_ERROR) {
    ++snap.error_frames;
    fmt(r, sizeof r, "error frame on the bus (id 0x%X)", f.id);
    raise(r);
    to_python(f);
    return;
  }
  const uint32_t fc = f.id & 0x780, node = f.id & 0x7F;
  const int i = (f.flags & (FLAG_EXTENDED | FLAG_RTR)) || f.id > 0x7FF ? -1 : axis_of_node(node);
  if (i < 0 || (fc != COB_TPDO1 && fc != COB_TPDO2 && fc != COB_EMCY && fc != COB_SDO_TX && fc != COB_HEARTBEAT)) {
    ++snap.unknown_frames;
    fmt(snap.last_bad_frame, sizeof snap.last_bad_frame, "unknown frame id 0x%X (%d bytes%s)", f.id, f.len,
        f.flags & FLAG_RTR ? ", RTR" : "");
    to_python(f);
    return;
  }
  AxisSnapshot& a = snap.axes[i];
  if (f.len < 6 || (fc != COB_TPDO1 && fc != COB_TPDO2)) who(i, w, sizeof w);  // not for every TPDO
  if (fc == COB_TPDO1) {
    if (f.len < 6) {
      fmt(r, sizeof r, "TPDO1 0x%X from %s: %d bytes, want 6 (statusword, position)", f.id, w, f.len);
      return bad_frame(r);
    }
    a.statusword = rd16(f.data);
    a.position_counts = rd32(f.data + 2);
    a.position = to_rad(cfg.axes[i], a.position_counts, a.tpdos ? &a.position : nullptr);
    a.feedback_time = cyc.last_sync_stamp;  // CSP drives latch at the SYNC; the TPDO answers the last one
    sup.sync_at_fb[i] = snap.syncs;
    ++a.tpdos;
    a.has_feedback = true;
  } else if (fc == COB_TPDO2) {
    if (f.len < 4) {
      fmt(r, sizeof r, "TPDO2 0x%X from %s: %d bytes, want 4 (velocity)", f.id, w, f.len);
      return bad_frame(r);
    }
    a.velocity_counts = rd32(f.data);
    a.velocity = a.velocity_counts / cfg.axes[i].counts_per_rad;
  } else {
    to_python(f);
    if (fc == COB_HEARTBEAT) {
      if (f.len < 1) {
        fmt(r, sizeof r, "heartbeat 0x%X from %s: no data", f.id, w);
        return bad_frame(r);
      }
      a.heartbeat_ns = now;
      a.nmt_state = f.data[0] & 0x7F;
    } else if (fc == COB_EMCY) {
      if (f.len < 2) {
        fmt(r, sizeof r, "EMCY 0x%X from %s: %d bytes, want 8", f.id, w, f.len);
        return bad_frame(r);
      }
      const uint16_t code = rd16(f.data);
      a.last_emcy = code;
      if (code == 0) {
        if (a.last_emcy_text[0]) std::strncat(a.last_emcy_text, " (reset)", sizeof a.last_emcy_text - std::strlen(a.last_emcy_text) - 1);
        return;
      }
      emcy_text(code, a.last_emcy_text, sizeof a.last_emcy_text);
      fmt(r, sizeof r, "EMCY %s from %s", a.last_emcy_text, w);
      raise(r);
    }
  }
}

void Core::Impl::receive(int64_t now) {
  Frame f;
  while (bus.recv(f)) on_frame(f, now);
}

void Core::Impl::send_queued(int64_t now) {
  Frame f;
  while (mail.tx.pop(f)) send(now, f.id, f.data, f.len, f.flags);
}

}  // namespace fivebar
