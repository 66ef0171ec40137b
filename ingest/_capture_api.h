// The libsumo side of drivelog.ingest._capture: mirrors of the structs libsumo's getters return by value, the
// getters' signatures, and the table of their addresses (g_api) that bind() (_capture.cpp) fills from the
// loaded _libsumo extension; released() runs libsumo calls with the GIL released.

#ifndef DRIVELOG_INGEST_CAPTURE_API_H
#define DRIVELOG_INGEST_CAPTURE_API_H

#ifndef PY_SSIZE_T_CLEAN
#define PY_SSIZE_T_CLEAN
#endif
#include <Python.h>

#include <algorithm>
#include <string>
#include <utility>
#include <vector>

#include "_nogil.h"

namespace drivelog::capture {

// Mirrors of the libsumo structs returned by value (libsumo/TraCIDefs.h, SUMO 1.28).
struct Position {  // libsumo::TraCIPosition: TraCIResult's vtable pointer, then x, y, z
    void* vtable;
    double x, y, z;
    ~Position() {}  // non-trivial, as the original, so it is returned through memory the caller owns
};

struct NextTLS {  // libsumo::TraCINextTLSData
    std::string id;
    int tlIndex;
    double dist;
    char state;
};

struct CollisionData {  // libsumo::TraCICollision
    std::string collider, victim, colliderType, victimType;
    double colliderSpeed, victimSpeed;
    std::string type, lane;
    double pos;
};

struct JunctionFoe {  // libsumo::TraCIJunctionFoe
    std::string foeId;
    double egoDist, foeDist, egoExitDist, foeExitDist;
    std::string egoLane, foeLane;
    bool egoResponse, foeResponse;
};

struct Connection {  // libsumo::TraCIConnection (no base class, no virtual members)
    std::string approachedLane;
    bool hasPrio, isOpen, hasFoe;
    std::string approachedInternal, state, direction;
    double length;
};

using Str = const std::string&;
using IdListFn = std::vector<std::string> (*)();
using PositionFn = Position (*)(Str);
using DoubleFn = double (*)(Str);
using IntFn = int (*)(Str);
using StringFn = std::string (*)(Str);
using LeaderFn = std::pair<std::string, double> (*)(Str, double);
using NextTLSFn = std::vector<NextTLS> (*)(Str);
using FoesFn = std::vector<JunctionFoe> (*)(Str, double);
using DrivingDistanceFn = double (*)(Str, Str, double, int);
using TimeFn = double (*)();
using CollisionsFn = std::vector<CollisionData> (*)();
using LinksFn = std::vector<Connection> (*)(Str);
using IdsOfFn = std::vector<std::string> (*)(Str);
using StepFn = void (*)(double);
using SetAccelFn = void (*)(Str, double, double);
using ChangeLaneFn = void (*)(Str, int, double);

struct Api {
    IdListFn vehicle_ids;
    PositionFn position3d;
    DoubleFn speed, accel, angle, min_gap, distance, allowed_speed;
    LeaderFn leader;
    NextTLSFn next_tls;
    FoesFn junction_foes;
    StringFn lane_id, road_id, tls_state;
    IntFn lane_index, tls_phase;
    DrivingDistanceFn driving_distance;
    DoubleFn tls_next_switch;
    TimeFn time;
    CollisionsFn collisions;
    IdListFn arrived, teleporting;
    // the minor turn's foes (turn())
    DoubleFn lane_position, lane_length;
    LinksFn next_links, lane_links;
    IdsOfFn internal_foes, lane_vehicles;
    IdListFn lane_ids;
    // advance(): the ego's acceleration for the tick, and the step itself
    SetAccelFn set_accel;
    ChangeLaneFn change_lane;
    StepFn sim_step;
};

// The getters bind() found (g_bound: all of them); one table per process, as libsumo has one simulation.
inline Api g_api;
inline bool g_bound = false;

inline bool contains(const std::vector<std::string>& ids, const std::string& id) {
    return std::find(ids.begin(), ids.end(), id) != ids.end();
}

// Runs body() (libsumo calls only, no Python objects) with the GIL released; a C++ exception from a getter
// becomes a RuntimeError and false.
template <typename Body>
inline bool released(Body&& body) {
    return call_nogil(std::forward<Body>(body), "unknown C++ exception in a libsumo getter");
}

}  // namespace drivelog::capture

#endif  // DRIVELOG_INGEST_CAPTURE_API_H
