// The named records drivelog.ingest._capture returns: instances of the NamedTuple classes of
// drivelog.ingest.sim.tick_records, the one definition of their fields' names and order.
//
// The C++ names the fields it fills (a list of names per record, in the order its builder passes the values);
// load_fields() finds each name in the Python class's _fields at import, so a field renamed, added or removed
// on either side fails the import with the field's name instead of shifting values into the wrong slots.

#ifndef DRIVELOG_INGEST_CAPTURE_FIELDS_H
#define DRIVELOG_INGEST_CAPTURE_FIELDS_H

#ifndef PY_SSIZE_T_CLEAN
#define PY_SSIZE_T_CLEAN
#endif
#include <Python.h>

#include <cstddef>
#include <cstring>

namespace drivelog::capture {

inline constexpr char kRecordsModule[] = "drivelog.ingest.sim.tick_records";

// A NamedTuple class of kRecordsModule and, for the C++'s k-th name, that field's position in the class.
template <size_t N>
struct Fields {
    PyTypeObject* type = nullptr;
    Py_ssize_t slot[N] = {};
};

// Fills ``out`` from class ``name`` of ``module``; false with ImportError set if a name is missing or extra.
template <size_t N>
bool load_fields(PyObject* module, const char* name, const char* const (&names)[N], Fields<N>& out) {
    PyObject* cls = PyObject_GetAttrString(module, name);
    if (cls == nullptr) return false;
    if (!PyType_Check(cls) || !PyType_IsSubtype(reinterpret_cast<PyTypeObject*>(cls), &PyTuple_Type)) {
        PyErr_Format(PyExc_ImportError, "%s.%s is not a NamedTuple", kRecordsModule, name);
        Py_DECREF(cls);
        return false;
    }
    PyObject* fields = PyObject_GetAttrString(cls, "_fields");
    bool ok = fields != nullptr && PyTuple_Check(fields) && PyTuple_GET_SIZE(fields) == static_cast<Py_ssize_t>(N);
    if (fields != nullptr && !ok)
        PyErr_Format(PyExc_ImportError, "%s.%s has %zd fields, drivelog.ingest._capture fills %zu", kRecordsModule,
                     name, PyTuple_Check(fields) ? PyTuple_GET_SIZE(fields) : Py_ssize_t(-1), N);
    for (size_t k = 0; ok && k < N; ++k) {
        Py_ssize_t found = -1;
        for (Py_ssize_t i = 0; i < PyTuple_GET_SIZE(fields); ++i) {
            const char* field = PyUnicode_AsUTF8(PyTuple_GET_ITEM(fields, i));
            if (field != nullptr && std::strcmp(field, names[k]) == 0) found = i;
        }
        if (found < 0) {
            PyErr_Format(PyExc_ImportError, "%s.%s has no field %s", kRecordsModule, name, names[k]);
            ok = false;
        }
        out.slot[k] = found;
    }
    Py_XDECREF(fields);
    for (size_t k = 0; ok && k < N; ++k)
        for (size_t j = 0; ok && j < k; ++j)
            if (out.slot[j] == out.slot[k]) {
                PyErr_Format(PyExc_ImportError, "drivelog.ingest._capture names %s.%s twice", name, names[k]);
                ok = false;
            }
    if (!ok) {
        Py_DECREF(cls);
        return false;
    }
    Py_XDECREF(reinterpret_cast<PyObject*>(out.type));
    out.type = reinterpret_cast<PyTypeObject*>(cls);  // kept for the module's life
    return true;
}

// A new instance of ``f``'s class from ``values`` (references stolen, in the order of the names given to
// load_fields()); nullptr with the error set (and every value released) if any value is nullptr.
template <size_t N>
PyObject* build(const Fields<N>& f, PyObject* const (&values)[N]) {
    bool complete = f.type != nullptr;
    for (PyObject* v : values) complete = complete && v != nullptr;
    // a tuple subclass's instance as tuple.__new__ makes it: allocated with N items, then filled
    PyObject* out = complete ? f.type->tp_alloc(f.type, static_cast<Py_ssize_t>(N)) : nullptr;
    if (out == nullptr) {
        for (PyObject* v : values) Py_XDECREF(v);
        if (!PyErr_Occurred()) PyErr_SetString(PyExc_RuntimeError, "drivelog.ingest._capture: records not loaded");
        return nullptr;
    }
    for (size_t k = 0; k < N; ++k) PyTuple_SET_ITEM(out, f.slot[k], values[k]);
    return out;
}

}  // namespace drivelog::capture

#endif  // DRIVELOG_INGEST_CAPTURE_FIELDS_H
