// The minor turn's features of drivelog.ingest._capture (turn_new, turn): the per-network caches (TurnNet) and
// observe_turn(), through the libsumo getters of g_api.

#ifndef DRIVELOG_INGEST_CAPTURE_TURN_H
#define DRIVELOG_INGEST_CAPTURE_TURN_H

#ifndef PY_SSIZE_T_CLEAN
#define PY_SSIZE_T_CLEAN
#endif
#include <Python.h>

#include <algorithm>
#include <string>
#include <unordered_map>
#include <vector>

#include "_capture_api.h"

namespace drivelog::capture {

// drivelog.ingest.sim.turnfoe.TurnFoes.observe, call for call and comparison for comparison: the same libsumo
// getters in the same order, the same per-network caches (lane lengths, each turn's conflict lanes, which
// normal lane feeds each internal lane), so the three features are the Python path's bit for bit.

struct TurnNet {
    double lookahead = 60, time_cap = 10;
    long foes_cap = 3;
    bool fed = false;
    std::unordered_map<std::string, std::string> feeder;  // internal lane -> the normal lane whose link enters it
    std::unordered_map<std::string, std::vector<std::string>> foes;
    std::unordered_map<std::string, double> lengths;
};

inline constexpr char kTurnCapsule[] = "drivelog.ingest._capture.TurnNet";

inline void destroy_turn(PyObject* capsule) {
    delete static_cast<TurnNet*>(PyCapsule_GetPointer(capsule, kTurnCapsule));
}

inline PyObject* turn_new(PyObject*, PyObject* args) {
    auto* net = new TurnNet();
    if (!PyArg_ParseTuple(args, "ddl", &net->lookahead, &net->time_cap, &net->foes_cap)) {
        delete net;
        return nullptr;
    }
    PyObject* capsule = PyCapsule_New(net, kTurnCapsule, destroy_turn);
    if (capsule == nullptr) delete net;
    return capsule;
}

inline double lane_length(TurnNet& net, const std::string& lane) {
    auto it = net.lengths.find(lane);
    if (it != net.lengths.end()) return it->second;
    return net.lengths[lane] = g_api.lane_length(lane);
}

inline const std::vector<std::string>& conflicts(TurnNet& net, const std::string& via) {
    auto it = net.foes.find(via);
    if (it != net.foes.end()) return it->second;
    std::vector<std::string> chain{via};
    std::string next = via;
    while (true) {
        std::string after;
        for (const Connection& link : g_api.lane_links(next)) {
            if (!link.approachedInternal.empty()) {
                after = link.approachedInternal;
                break;
            }
        }
        if (after.empty() || contains(chain, after)) break;
        next = after;
        chain.push_back(next);
    }
    std::vector<std::string> found;
    for (const std::string& c : chain)
        for (std::string& f : g_api.internal_foes(c))
            if (!contains(chain, f) && !contains(found, f)) found.push_back(std::move(f));
    std::sort(found.begin(), found.end());
    return net.foes[via] = std::move(found);
}

inline void feed(TurnNet& net) {
    if (net.fed) return;
    for (const std::string& lane : g_api.lane_ids()) {
        if (!lane.empty() && lane[0] == ':') continue;
        for (const Connection& link : g_api.lane_links(lane))
            if (!link.approachedInternal.empty()) net.feeder[link.approachedInternal] = lane;
    }
    net.fed = true;
}

// (turn_foe_time, turn_foes, turn_distance); has_turn false: TurnFoes' NO_TURN.
inline bool observe_turn(TurnNet& net, const std::string& ego, const std::string& lane_id, double out[3]) {
    const Api& a = g_api;
    const double left = lane_length(net, lane_id) - a.lane_position(ego);
    if (left > net.lookahead) return false;
    std::string via;
    double wait;
    if (!lane_id.empty() && lane_id[0] == ':') {
        std::vector<Connection> exits = a.lane_links(lane_id);
        if (exits.empty() || exits[0].hasPrio) return false;
        via = lane_id, wait = left;
    } else {
        std::vector<Connection> links = a.next_links(ego);
        if (links.empty() || links[0].hasPrio || links[0].approachedInternal.empty()) return false;
        via = links[0].approachedInternal;
        wait = left + lane_length(net, via);
    }
    double soonest = net.time_cap;
    long count = 0;
    feed(net);
    for (const std::string& foe_lane : conflicts(net, via)) {
        const size_t inside = a.lane_vehicles(foe_lane).size();
        if (inside) soonest = 0.0, count += long(inside);
        auto source = net.feeder.find(foe_lane);
        if (source == net.feeder.end()) continue;
        bool red = false;
        for (const Connection& link : a.lane_links(source->second))
            if (link.approachedInternal == foe_lane && (link.state == "r" || link.state == "R")) red = true;
        if (red) continue;
        const double length = lane_length(net, source->second);
        for (const std::string& vid : a.lane_vehicles(source->second)) {
            const double d = length - a.lane_position(vid);
            const double s = a.speed(vid);
            const double time_s = d / (s < 0.5 ? 0.5 : s);  // Python's max(s, 0.5), NaN included
            if (d <= net.lookahead && time_s < net.time_cap) {
                if (time_s < soonest) soonest = time_s;
                count += 1;
            }
        }
    }
    const double w = 0.0 > wait ? 0.0 : wait;  // min(max(wait, 0.0), lookahead) as Python compares
    out[0] = soonest / net.time_cap;
    out[1] = double(count < net.foes_cap ? count : net.foes_cap) / double(net.foes_cap);
    out[2] = (net.lookahead < w ? net.lookahead : w) / net.lookahead;
    return true;
}

inline PyObject* turn(PyObject*, PyObject* args) {
    PyObject* capsule;
    const char *ego, *lane;
    if (!PyArg_ParseTuple(args, "Oss", &capsule, &ego, &lane)) return nullptr;
    if (!g_bound) {
        PyErr_SetString(PyExc_RuntimeError, "_capture.bind() has not found libsumo");
        return nullptr;
    }
    auto* net = static_cast<TurnNet*>(PyCapsule_GetPointer(capsule, kTurnCapsule));
    if (net == nullptr) return nullptr;
    std::string ego_id(ego), lane_id(lane);
    double out[3] = {0, 0, 0};
    bool found = false;
    if (!released([&] { found = observe_turn(*net, ego_id, lane_id, out); })) return nullptr;
    if (!found) Py_RETURN_NONE;
    return Py_BuildValue("(ddd)", out[0], out[1], out[2]);
}

}  // namespace drivelog::capture

#endif  // DRIVELOG_INGEST_CAPTURE_TURN_H
