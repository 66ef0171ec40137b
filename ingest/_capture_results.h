// The Python objects drivelog.ingest._capture returns for a gathered tick: tick()'s CapturedTick and
// advance()/collect()'s RuledTick, with its Record and Series, instances of the NamedTuple classes of
// drivelog.ingest.sim.tick_records (their fields' one definition; see _capture_fields.h).
//
// Every function returns a new reference, or nullptr with a Python error set and nothing leaked.

#ifndef DRIVELOG_INGEST_CAPTURE_RESULTS_H
#define DRIVELOG_INGEST_CAPTURE_RESULTS_H

#ifndef PY_SSIZE_T_CLEAN
#define PY_SSIZE_T_CLEAN
#endif
#include <Python.h>

#include <algorithm>
#include <cmath>
#include <cstddef>
#include <iterator>
#include <string>
#include <vector>

#include "_capture_fields.h"
#include "_capture_state.h"

namespace drivelog::capture {

// The records' classes (drivelog.ingest.sim.tick_records) and the fields each builder below fills, by name.
inline constexpr const char* kCapturedNames[] = {
    "actor_ids", "actor_count", "near", "ego", "leader", "next_tls", "signal", "foe", "lane", "driving_distance_m",
    "distance_m", "allowed_speed_mps", "tls_states", "hits", "arrived", "teleporting"};
inline constexpr const char* kRuledNames[] = {
    "actor_ids", "actor_count", "near", "ego", "leader", "next_tls", "lane", "remaining_m", "distance_m",
    "speed_limit_mps", "tls_states", "hits", "red_light", "outcome", "idle_free", "signal_change_s", "foe", "drive",
    "obs", "turn", "record"};
inline constexpr const char* kRecordNames[] = {
    "jerk_mps3", "route_progress", "ttc_s", "emergency_brake", "reward", "terms", "series"};
inline constexpr const char* kSeriesNames[] = {
    "accel", "ttc", "speed", "distance", "progress", "reward", "collision", "red_light"};

inline Fields<std::size(kCapturedNames)> g_captured;
inline Fields<std::size(kRuledNames)> g_ruled;
inline Fields<std::size(kRecordNames)> g_record;
inline Fields<std::size(kSeriesNames)> g_series;
inline PyObject* g_collision = nullptr;  // tick_records.Collision

// Called once, at the module's import; false with ImportError set if a class and the names above disagree.
inline bool load_records() {
    PyObject* m = PyImport_ImportModule(kRecordsModule);
    if (m == nullptr) return false;
    bool ok = load_fields(m, "CapturedTick", kCapturedNames, g_captured)
        && load_fields(m, "RuledTick", kRuledNames, g_ruled) && load_fields(m, "Record", kRecordNames, g_record)
        && load_fields(m, "Series", kSeriesNames, g_series);
    if (ok) {
        Py_XDECREF(g_collision);
        g_collision = PyObject_GetAttrString(m, "Collision");
        ok = g_collision != nullptr;
    }
    Py_DECREF(m);
    return ok;
}

inline PyObject* str(const std::string& s) {
    return PyUnicode_DecodeUTF8(s.data(), static_cast<Py_ssize_t>(s.size()), "surrogateescape");
}

inline PyObject* py_bool(bool b) {
    PyObject* o = b ? Py_True : Py_False;
    Py_INCREF(o);
    return o;
}

inline PyObject* none() {
    Py_INCREF(Py_None);
    return Py_None;
}

// The kept actors' ids. The last tick's string objects are reused for the ids it had (vehicles stay for many
// ticks, listed in the same order: one forward pass, looking a few places ahead, finds them), so a tick makes
// strings for new ids only.
inline PyObject* ids_list(Capture& c) {
    const size_t m = c.kept.size();
    PyObject* ids = PyList_New(static_cast<Py_ssize_t>(m));
    if (ids == nullptr) return nullptr;
    std::vector<std::string> keys;
    std::vector<PyObject*> objs;
    keys.reserve(m);
    objs.reserve(m);
    size_t p = 0;
    for (size_t j = 0; j < m; ++j) {
        const std::string& id = c.ids[c.kept[j]];
        const size_t end = std::min(c.id_keys.size(), p + 8);  // a few arrivals or departures in between
        size_t q = p;
        while (q < end && c.id_keys[q] != id) ++q;
        PyObject* s;
        if (q < end) {
            s = c.id_objs[q];
            Py_INCREF(s);
            p = q + 1;
        } else {
            s = str(id);
        }
        if (s == nullptr) {
            for (PyObject* o : objs) Py_DECREF(o);
            Py_DECREF(ids);
            return nullptr;
        }
        PyList_SET_ITEM(ids, static_cast<Py_ssize_t>(j), s);
        Py_INCREF(s);  // the cache's reference
        keys.push_back(id);
        objs.push_back(s);
    }
    for (PyObject* o : c.id_objs) Py_DECREF(o);
    c.id_keys.swap(keys);
    c.id_objs.swap(objs);
    return ids;
}

// A list of floats.
inline PyObject* doubles(const std::vector<double>& values) {
    PyObject* out = PyList_New(static_cast<Py_ssize_t>(values.size()));
    if (out == nullptr) return nullptr;
    for (size_t j = 0; j < values.size(); ++j) {
        PyObject* f = PyFloat_FromDouble(values[j]);
        if (f == nullptr) {
            Py_DECREF(out);
            return nullptr;
        }
        PyList_SET_ITEM(out, static_cast<Py_ssize_t>(j), f);
    }
    return out;
}

// The nearest-actor features (None without an ego).
inline PyObject* near_list(const Capture& c) { return c.has_ego ? doubles(c.features) : none(); }

// Every light's state string, each reused from the last tick while unchanged.
inline PyObject* states_list(Capture& c) {
    PyObject* states = PyList_New(static_cast<Py_ssize_t>(c.tls_ids.size()));
    if (states == nullptr) return nullptr;
    for (size_t i = 0; i < c.tls_ids.size(); ++i) {
        if (c.tls_state_objs[i] == nullptr || c.tls_state_strs[i] != c.tls_states[i]) {
            PyObject* s = str(c.tls_states[i]);
            if (s == nullptr) {
                Py_DECREF(states);
                return nullptr;
            }
            Py_XDECREF(c.tls_state_objs[i]);
            c.tls_state_objs[i] = s;
            c.tls_state_strs[i] = c.tls_states[i];
        }
        Py_INCREF(c.tls_state_objs[i]);
        PyList_SET_ITEM(states, static_cast<Py_ssize_t>(i), c.tls_state_objs[i]);
    }
    return states;
}

// The ego's collisions as tick_records.Collision(collider, victim, kind).
inline PyObject* hits_list(const Capture& c) {
    PyObject* hits = PyList_New(0);
    if (hits == nullptr) return nullptr;
    for (const CollisionData& h : c.hits) {
        PyObject* t = PyObject_CallFunction(g_collision, "NNN", str(h.collider), str(h.victim), str(h.type));
        if (t == nullptr || PyList_Append(hits, t) < 0) {
            Py_XDECREF(t);
            Py_DECREF(hits);
            return nullptr;
        }
        Py_DECREF(t);
    }
    return hits;
}

// The four lists every result starts from; false (and nothing owned) on failure. ``lean``: no actor ids, nearest
// actors' features or light states (empty lists, None), the ego's collisions only.
inline bool lists(Capture& c, PyObject* out[4], bool lean = false) {
    out[0] = lean ? PyList_New(0) : ids_list(c);
    out[1] = out[0] ? (lean ? none() : near_list(c)) : nullptr;
    out[2] = out[1] ? (lean ? PyList_New(0) : states_list(c)) : nullptr;
    out[3] = out[2] ? hits_list(c) : nullptr;
    if (out[3] != nullptr) return true;
    for (int i = 0; i < 3; ++i) Py_XDECREF(out[i]);
    return false;
}

inline PyObject* foe_tuple(const Capture& c) {
    return c.has_foe ? Py_BuildValue("(ddNdd)", c.foe_ego_dist, c.foe_time, py_bool(c.foe_yield), c.foe_ego_exit,
                                     c.foe_clear)
                     : none();
}

// tick()'s result: a tick_records.CapturedTick.
inline PyObject* result(Capture& c) {
    PyObject* l[4];
    if (!lists(c, l)) return nullptr;
    PyObject *ego, *leader, *tls, *signal, *foe, *lane, *driving, *distance, *allowed;
    if (c.has_ego) {
        ego = Py_BuildValue("(dddddd)", c.ego_state[0], c.ego_state[1], c.ego_state[2], c.ego_state[3], c.ego_state[4],
                            c.ego_state[5]);
        leader = c.has_leader ? Py_BuildValue("(Ndd)", str(c.leader_id), c.leader_gap, c.leader_speed) : none();
        if (c.has_tls) {
            tls = Py_BuildValue("(NidN)", str(c.tls.id), c.tls.tlIndex, c.tls.dist,
                                PyUnicode_FromStringAndSize(&c.tls.state, 1));
            signal = Py_BuildValue("(did)", c.next_switch, c.phase, c.now);
        } else {
            tls = none();
            signal = none();
        }
        foe = foe_tuple(c);
        lane = Py_BuildValue("(NNi)", str(c.lane), str(c.road), c.lane_index);
        driving = PyFloat_FromDouble(c.driving_distance);
        distance = PyFloat_FromDouble(c.distance);
        allowed = PyFloat_FromDouble(c.allowed_speed);
    } else {
        ego = none(), leader = none(), tls = none(), signal = none(), foe = none(), lane = none();
        driving = none(), distance = none(), allowed = none();
    }
    // in kCapturedNames' order; build() steals each reference (and releases them all if one is nullptr)
    return build(g_captured, {l[0], PyLong_FromSize_t(c.kept.size()), l[1], ego, leader, tls, signal, foe, lane,
                              driving, distance, allowed, l[2], l[3], py_bool(c.arrived), py_bool(c.teleporting)});
}

// The ruled tick's tick_records.Record; None before the ego's first tick.
inline PyObject* record_tuple(const Capture& c) {
    const Ruled& e = c.ruled;
    if (!e.has_last_ego) return none();
    const auto& l = e.last_ego;
    PyObject* terms = none();
    if (e.has_terms) {
        Py_DECREF(terms);
        const double* t = e.terms;
        terms = Py_BuildValue("(ddddddddd)", t[0], t[1], t[2], t[3], t[4], t[5], t[6], t[7], t[8]);
    }
    PyObject* series = build(g_series, {PyFloat_FromDouble(l.accel), PyFloat_FromDouble(e.ttc_after),
                                        PyFloat_FromDouble(l.speed), PyFloat_FromDouble(l.distance),
                                        PyFloat_FromDouble(l.progress), PyFloat_FromDouble(e.reward),
                                        py_bool(!c.hits.empty()), py_bool(e.red)});
    return build(g_record, {PyFloat_FromDouble(l.jerk), PyFloat_FromDouble(l.progress), PyFloat_FromDouble(l.ttc),
                            py_bool(e.brake), PyFloat_FromDouble(e.reward), terms, series});
}

// advance()/collect()'s result, a tick_records.RuledTick: the raw tick after the rules; ``lean``
// (a tick whose records nobody builds) leaves the actors and lights out unless the tick ends the episode.
inline PyObject* ruled_result(Capture& c, bool lean = false) {
    const Ruled& e = c.ruled;
    lean = lean && e.outcome == kNone;
    PyObject* l[4];
    if (!lists(c, l, lean)) return nullptr;
    PyObject *ego, *leader, *lane;
    if (c.has_ego) {
        ego = Py_BuildValue("(dddddd)", c.ego_state[0], c.ego_state[1], c.ego_state[2], c.ego_state[3], c.ego_state[4],
                            c.ego_state[5]);
        leader = c.has_leader ? Py_BuildValue("(Ndd)", str(c.leader_id), c.leader_gap, c.leader_speed)
                              : Py_BuildValue("(sdd)", "", INFINITY, 0.0);
        lane = Py_BuildValue("(Nil)", str(c.lane), c.lane_index, e.lane_count);
    } else {
        ego = none();
        leader = Py_BuildValue("(sdd)", "", INFINITY, 0.0);
        lane = Py_BuildValue("(sil)", "", 0, 1L);
    }
    PyObject* tls = c.has_ego && c.has_tls
        ? Py_BuildValue("(Nd)", PyUnicode_FromStringAndSize(&c.tls.state, 1), c.tls.dist)
        : Py_BuildValue("(sd)", "", INFINITY);
    const double distance = c.has_ego ? c.distance : 0.0, limit = c.has_ego ? c.allowed_speed : 0.0;
    PyObject *obs = none(), *turn = none();
    if (c.has_obs) {
        Py_DECREF(obs);
        Py_DECREF(turn);
        obs = doubles(c.obs);
        turn = Py_BuildValue("(ddd)", c.turn[0], c.turn[1], c.turn[2]);
    }
    const size_t count = lean ? 0 : c.kept.size();
    PyObject* drive = Py_BuildValue("(dd(dd)d)", e.last_speed, e.last_limit, e.last_gap, e.last_leader_speed,
                                    e.last_tls_m);
    // in kRuledNames' order; build() steals each reference (and releases them all if one is nullptr)
    return build(g_ruled, {l[0], PyLong_FromSize_t(count), l[1], ego, leader, tls, lane, PyFloat_FromDouble(e.remaining),
                           PyFloat_FromDouble(distance), PyFloat_FromDouble(limit), l[2], l[3], py_bool(e.red),
                           PyLong_FromLong(e.outcome), py_bool(e.idle_free), PyFloat_FromDouble(e.signal_change),
                           c.has_ego ? foe_tuple(c) : none(), drive, obs, turn, record_tuple(c)});
}

}  // namespace drivelog::capture

#endif  // DRIVELOG_INGEST_CAPTURE_RESULTS_H
