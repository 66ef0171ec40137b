// drivelog.store._encode: a record's protobuf payload in one C call, byte for byte what store/codec.py writes.
//
// The recorder encodes three records a tick (ego, actors, lights). Through protobuf's Python API the ego costs
// a dict of 37 attributes, a message built from it and a serialisation; the columnar records cost a dozen numpy
// conversions and joins. Here one call reads the record's attributes in a fixed order (``spec``, built once per
// channel by codec.py) and writes their wire bytes:
//
//   encode(record, spec) -> bytes, spec a tuple of (attribute name, field number, kind) in emission order.
//
// Kinds (codec._WIRE_KINDS): 0 unsigned varint (uint32, 64-bit range only for uint64 fields: kind 1), 2 int32,
// 3 int64 (negative values as ten-byte two's-complement varints, as protobuf writes them), 4 double (fixed64,
// written when its bits are not all zero: -0.0 and NaN are written, as upb does), 5 bool, 6 string (UTF-8),
// 7 packed repeated float (a native 1-D float32 buffer is copied; a float64 buffer, or a list or tuple of Python
// floats, is cast element by element, the C cast numpy and protobuf both use), 8 repeated string. Scalars equal to their default and empty
// lists are left out, as proto3 does. A value of the wrong type or out of range raises TypeError/ValueError/
// OverflowError, so codec.py falls back to protobuf's own encoder, which raises its usual error.

#define PY_SSIZE_T_CLEAN
#include <Python.h>

#include <cstdint>
#include <cstring>
#include <string>

namespace {

enum Kind { kUint32 = 0, kUint64 = 1, kInt32 = 2, kInt64 = 3, kDouble = 4, kBool = 5, kString = 6,
            kFloats = 7, kStrings = 8 };

void put_varint(std::string& out, uint64_t value) {
    while (value > 0x7F) {
        out.push_back(char((value & 0x7F) | 0x80));
        value >>= 7;
    }
    out.push_back(char(value));
}

void put_tag(std::string& out, long number, int wire) { put_varint(out, (uint64_t(number) << 3) | uint64_t(wire)); }

bool put_string(std::string& out, long number, PyObject* text) {
    if (!PyUnicode_Check(text)) {
        PyErr_SetString(PyExc_TypeError, "expected str");
        return false;
    }
    Py_ssize_t size = 0;
    const char* raw = PyUnicode_AsUTF8AndSize(text, &size);
    if (raw == nullptr) return false;
    put_tag(out, number, 2);
    put_varint(out, uint64_t(size));
    out.append(raw, size_t(size));
    return true;
}

// float32 bytes of a native float32/float64 buffer (copied / cast) or of a list or tuple of Python floats (cast);
// false with TypeError for anything else (an int array, say), which codec.py hands to numpy's conversion.
bool float_bytes(PyObject* value, std::string& raw) {
    if (PyList_Check(value) || PyTuple_Check(value)) {
        Py_ssize_t n = PySequence_Fast_GET_SIZE(value);
        PyObject** items = PySequence_Fast_ITEMS(value);
        raw.resize(size_t(n) * 4);
        for (Py_ssize_t i = 0; i < n; ++i) {
            if (!PyFloat_CheckExact(items[i])) {
                PyErr_SetString(PyExc_TypeError, "expected floats");
                return false;
            }
            float f = float(PyFloat_AS_DOUBLE(items[i]));
            std::memcpy(&raw[size_t(i) * 4], &f, 4);
        }
        return true;
    }
    Py_buffer view;
    if (!PyObject_CheckBuffer(value) || PyObject_GetBuffer(value, &view, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT) != 0) {
        PyErr_Clear();
        PyErr_SetString(PyExc_TypeError, "expected a float32 or float64 array");
        return false;
    }
    std::string format = view.format ? view.format : "B";
    if (!format.empty() && (format[0] == '<' || format[0] == '=' || format[0] == '@')) format.erase(0, 1);
    bool ok = view.ndim == 1 && (format == "f" || format == "d");
    if (ok && format == "f") {
        raw.assign(static_cast<const char*>(view.buf), size_t(view.len));
    } else if (ok) {
        const double* d = static_cast<const double*>(view.buf);
        Py_ssize_t n = view.len / Py_ssize_t(sizeof(double));
        raw.resize(size_t(n) * 4);
        for (Py_ssize_t i = 0; i < n; ++i) {
            float f = float(d[i]);
            std::memcpy(&raw[size_t(i) * 4], &f, 4);
        }
    }
    PyBuffer_Release(&view);
    if (!ok) PyErr_SetString(PyExc_TypeError, "expected a float32 or float64 array");
    return ok;
}

bool put_int(std::string& out, long number, PyObject* value, int kind) {
    if (!PyLong_CheckExact(value)) {  // numpy integers, bools, floats: protobuf's own encoder decides
        PyErr_SetString(PyExc_TypeError, "expected an int");
        return false;
    }
    uint64_t u = 0;
    if (kind == kUint64) {
        u = PyLong_AsUnsignedLongLong(value);
        if (u == static_cast<uint64_t>(-1) && PyErr_Occurred()) return false;
    } else {
        long long v = PyLong_AsLongLong(value);
        if (v == -1 && PyErr_Occurred()) return false;
        bool in_range = kind == kInt64 || (kind == kUint32 && v >= 0 && v <= 0xFFFFFFFFLL)
                        || (kind == kInt32 && v >= -2147483648LL && v <= 2147483647LL);
        if (!in_range) {
            PyErr_SetString(PyExc_OverflowError, "integer out of the field's range");
            return false;
        }
        u = static_cast<uint64_t>(v);  // negative int32/int64: the 64-bit two's complement, ten bytes
    }
    if (u == 0) return true;
    put_tag(out, number, 0);
    put_varint(out, u);
    return true;
}

bool put_field(std::string& out, long number, int kind, PyObject* value) {
    switch (kind) {
        case kUint32: case kUint64: case kInt32: case kInt64:
            return put_int(out, number, value, kind);
        case kDouble: {
            if (!PyFloat_CheckExact(value)) {
                PyErr_SetString(PyExc_TypeError, "expected a float");
                return false;
            }
            double d = PyFloat_AS_DOUBLE(value);
            if (d == -1.0 && PyErr_Occurred()) return false;
            uint64_t bits;
            std::memcpy(&bits, &d, 8);
            if (bits == 0) return true;
            put_tag(out, number, 1);
            out.append(reinterpret_cast<const char*>(&bits), 8);
            return true;
        }
        case kBool: {
            if (!PyBool_Check(value)) {
                PyErr_SetString(PyExc_TypeError, "expected a bool");
                return false;
            }
            if (value == Py_True) {
                put_tag(out, number, 0);
                out.push_back('\x01');
            }
            return true;
        }
        case kString:
            if (PyUnicode_Check(value) && PyUnicode_GET_LENGTH(value) == 0) return true;
            return put_string(out, number, value);
        case kFloats: {
            std::string raw;
            if (!float_bytes(value, raw)) return false;
            if (raw.empty()) return true;
            put_tag(out, number, 2);
            put_varint(out, raw.size());
            out += raw;
            return true;
        }
        case kStrings: {
            PyObject* seq = PySequence_Fast(value, "expected a list of str");
            if (seq == nullptr) return false;
            Py_ssize_t n = PySequence_Fast_GET_SIZE(seq);
            PyObject** items = PySequence_Fast_ITEMS(seq);
            for (Py_ssize_t i = 0; i < n; ++i) {
                if (!put_string(out, number, items[i])) {
                    Py_DECREF(seq);
                    return false;
                }
            }
            Py_DECREF(seq);
            return true;
        }
        default:
            PyErr_SetString(PyExc_ValueError, "unknown field kind");
            return false;
    }
}

PyObject* encode(PyObject*, PyObject* args) {
    PyObject *record, *spec;
    if (!PyArg_ParseTuple(args, "OO!", &record, &PyTuple_Type, &spec)) return nullptr;
    std::string out;
    out.reserve(512);
    Py_ssize_t n = PyTuple_GET_SIZE(spec);
    for (Py_ssize_t i = 0; i < n; ++i) {
        PyObject* entry = PyTuple_GET_ITEM(spec, i);
        PyObject *name;
        long number, kind;
        if (!PyTuple_Check(entry) || !PyArg_ParseTuple(entry, "Oll", &name, &number, &kind)) {
            if (!PyErr_Occurred()) PyErr_SetString(PyExc_TypeError, "spec entries are (name, number, kind)");
            return nullptr;
        }
        PyObject* value = PyObject_GetAttr(record, name);
        if (value == nullptr) return nullptr;
        bool ok = put_field(out, number, int(kind), value);
        Py_DECREF(value);
        if (!ok) return nullptr;
    }
    return PyBytes_FromStringAndSize(out.data(), Py_ssize_t(out.size()));
}

PyMethodDef kMethods[] = {
    {"encode", encode, METH_VARARGS, "encode(record, spec) -> the record's protobuf payload bytes"},
    {nullptr, nullptr, 0, nullptr},
};

PyModuleDef kModule = {PyModuleDef_HEAD_INIT, "_encode", "drivelog's compiled record encoder", -1, kMethods};

}  // namespace

PyMODINIT_FUNC PyInit__encode() { return PyModule_Create(&kModule); }
