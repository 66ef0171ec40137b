// The gathering of drivelog.ingest._capture: one tick's state read through the libsumo getters (g_api) into a
// Capture, with the GIL released (no Python object is touched here).

#ifndef DRIVELOG_INGEST_CAPTURE_GATHER_H
#define DRIVELOG_INGEST_CAPTURE_GATHER_H

#include <algorithm>
#include <cmath>
#include <cstddef>
#include <string>
#include <utility>
#include <vector>

#include "_capture_api.h"
#include "_capture_state.h"

namespace drivelog::capture {

inline double clip1(double v) { return v < -1.0 ? -1.0 : (1.0 < v ? 1.0 : v); }  // Python's min(v, 1.0) on NaN

// shaping.near_features from the columns of the last tick (m actors) and the ego's state.
inline void near_features(Capture& c, size_t m) {
    c.features.clear();
    const float* b = c.block.data();
    const float ex = static_cast<float>(c.ego_state[0]), ey = static_cast<float>(c.ego_state[1]);
    const double head = c.ego_state[5] * (M_PI / 180.0);
    const double sin_h = std::sin(head), cos_h = std::cos(head);
    for (size_t j : c.near) {
        const double dx = static_cast<float>(b[j] - ex), dy = static_cast<float>(b[m + j] - ey);
        const double speed = b[3 * m + j];
        c.features.push_back(clip1((dx * sin_h + dy * cos_h) / c.near_scale));
        c.features.push_back(clip1((dy * sin_h - dx * cos_h) / c.near_scale));
        c.features.push_back((speed - c.ego_state[3]) / c.speed_scale);
    }
    for (size_t j = c.near.size(); j < c.nearest; ++j) {
        c.features.push_back(1.0);
        c.features.push_back(1.0);
        c.features.push_back(0.0);
    }
}

// The libsumo calls; no Python objects are touched here (the GIL is released).
// Every vehicle's position, speed, acceleration and angle (``whole``), or only the ego's (a lean tick: the
// same getters on the ego alone); the ego's index in ``c.ids`` (``c.ids.size()`` if it is not in the network).
inline size_t read_vehicles(Capture& c, bool whole) {
    const Api& a = g_api;
    c.ids = a.vehicle_ids();
    const size_t n = c.ids.size();
    const size_t k = static_cast<size_t>(std::find(c.ids.begin(), c.ids.end(), c.ego_id) - c.ids.begin());
    if (!whole) {
        if (k < n) {
            const Position p = a.position3d(c.ego_id);
            c.ego_state[0] = p.x, c.ego_state[1] = p.y, c.ego_state[2] = p.z;
            c.ego_state[3] = a.speed(c.ego_id), c.ego_state[4] = a.accel(c.ego_id), c.ego_state[5] = a.angle(c.ego_id);
        }
        return k;
    }
    for (auto* v : {&c.x, &c.y, &c.z, &c.speed, &c.accel, &c.angle}) v->resize(n);
    for (size_t i = 0; i < n; ++i) {
        const std::string& id = c.ids[i];
        Position p = a.position3d(id);
        c.x[i] = p.x, c.y[i] = p.y, c.z[i] = p.z;
        c.speed[i] = a.speed(id);
        c.accel[i] = a.accel(id);
        c.angle[i] = a.angle(id);
    }
    if (k < n) {
        c.ego_state[0] = c.x[k], c.ego_state[1] = c.y[k], c.ego_state[2] = c.z[k];
        c.ego_state[3] = c.speed[k], c.ego_state[4] = c.accel[k], c.ego_state[5] = c.angle[k];
    }
    return k;
}

// The actor columns of every vehicle but the ego (``k``) within the radius, and the nearest ones' features.
inline void actor_block(Capture& c, size_t k) {
    const size_t n = c.ids.size();
    const double ex = c.ego_state[0], ey = c.ego_state[1];
    std::vector<float> dist;
    dist.reserve(n);
    for (size_t i = 0; i < n; ++i) {
        if (i == k) continue;
        const float d = static_cast<float>(std::hypot(c.x[i] - ex, c.y[i] - ey));
        if (c.has_radius && !(d <= c.radius)) continue;
        c.kept.push_back(i);
        dist.push_back(d);
    }
    const size_t m = c.kept.size();
    c.block.resize(kRows * m);
    float* b = c.block.data();
    for (size_t j = 0; j < m; ++j) {
        const size_t i = c.kept[j];
        b[j] = static_cast<float>(c.x[i]);
        b[m + j] = static_cast<float>(c.y[i]);
        b[2 * m + j] = static_cast<float>(c.z[i]);
        b[3 * m + j] = static_cast<float>(c.speed[i]);
        b[4 * m + j] = static_cast<float>(c.accel[i]);
        b[5 * m + j] = static_cast<float>(c.angle[i]);
        b[6 * m + j] = dist[j];
    }
    const size_t take = std::min(c.nearest, m);
    if (take) {
        c.near.resize(m);
        for (size_t j = 0; j < m; ++j) c.near[j] = j;
        auto closer = [&dist](size_t p, size_t q) { return dist[p] < dist[q] || (dist[p] == dist[q] && p < q); };
        std::partial_sort(c.near.begin(), c.near.begin() + take, c.near.end(), closer);
        c.near.resize(take);
    }
    near_features(c, m);
}

// The tick's state. ``whole``: every vehicle, the actor columns, the junction foes and every light's state; a lean
// tick (a held tick nobody observes or builds records of) reads only what the tick rules use: the ego's own
// values, its leader, next light and lane, the collisions, arrivals and teleports (the same values either way).
inline void gather(Capture& c, bool whole = true) {
    const Api& a = g_api;
    const size_t k = read_vehicles(c, whole);
    const size_t n = c.ids.size();
    c.has_ego = k < n;
    c.kept.clear();
    c.near.clear();
    c.block.clear();
    c.has_leader = c.has_tls = c.has_foe = false;
    if (c.has_ego) {
        if (whole) actor_block(c, k);
        const std::string& ego = c.ego_id;
        std::pair<std::string, double> leader = a.leader(ego, c.leader_lookahead);
        if (!leader.first.empty()) {
            // getLeader returns the next vehicle on the ego's own lane however far: one beyond the lookahead
            // is no leader (the Python path's `gap <= leader_lookahead_m`, false for NaN as here)
            const double gap = leader.second + a.min_gap(ego);
            if (gap <= c.leader_lookahead) {
                c.has_leader = true;
                c.leader_gap = gap;
                c.leader_speed = a.speed(leader.first);
                c.leader_id = std::move(leader.first);
            }
        }
        std::vector<NextTLS> ahead = a.next_tls(ego);
        if (!ahead.empty()) {
            c.has_tls = true;
            c.tls = ahead[0];
            c.next_switch = a.tls_next_switch(c.tls.id);
            c.phase = a.tls_phase(c.tls.id);
            c.now = a.time();
        }
        std::vector<JunctionFoe> foes = whole ? a.junction_foes(ego, c.foe_lookahead) : std::vector<JunctionFoe>();
        double best = INFINITY;
        for (const JunctionFoe& f : foes) {
            double s = 0.0;
            for (size_t i = 0; i < n; ++i) {
                if (c.ids[i] == f.foeId) {
                    s = c.speed[i];
                    break;
                }
            }
            const double v = s < 0.5 ? 0.5 : s;  // Python's max(s, 0.5), NaN included
            const double t = f.foeDist / v;
            if (t < best) {
                best = t;
                c.has_foe = true;
                c.foe_ego_dist = f.egoDist, c.foe_time = t, c.foe_yield = f.egoResponse;
                c.foe_ego_exit = f.egoExitDist, c.foe_clear = f.foeExitDist / v;
            }
        }
        c.lane = a.lane_id(ego);
        c.road = a.road_id(ego);
        c.lane_index = a.lane_index(ego);
        c.driving_distance = a.driving_distance(ego, c.to_edge, c.to_pos, 0);
        c.distance = a.distance(ego);
        c.allowed_speed = a.allowed_speed(ego);
    }
    c.tls_states.resize(whole ? c.tls_ids.size() : 0);  // lean: crossed_red reads the one light it needs
    for (size_t i = 0; i < c.tls_states.size(); ++i) c.tls_states[i] = a.tls_state(c.tls_ids[i]);
    c.hits.clear();
    for (CollisionData& h : a.collisions())
        if (h.collider == c.ego_id || h.victim == c.ego_id) c.hits.push_back(std::move(h));
    c.arrived = contains(a.arrived(), c.ego_id);
    c.teleporting = contains(a.teleporting(), c.ego_id);
}

}  // namespace drivelog::capture

#endif  // DRIVELOG_INGEST_CAPTURE_GATHER_H
