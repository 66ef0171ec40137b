// drivelog.store._chunkwalk: the indexer's per-message work on a decompressed MCAP chunk, in C++.
//
// The pure-Python indexer (store/mcap_scan.py, store/actor_columns.py) spends a few microseconds of Python per
// message: one struct call and one slice per record of the chunk, then per actors tick a header parse, a layout
// check and a slice. Here that is two calls per chunk:
//
// * walk(records): the (channel id, start, end) of every message record of the chunk, in file order, as int64
//   triples; None for anything the Python walk would not read as plain messages (a channel record inside the
//   chunk, a record that runs past the chunk, a message record too short for its header), so the caller reads
//   that chunk with the Python walk, which raises the error it always raised.
// * cut_actors(records, spans, tags): for each actors payload records[start:end] of ``spans``, whether the
//   Python fast path of ActorColumns.add would take it (its header fields 1..3 leading, then the 7 packed float
//   fields in our encoder's layout: tag, minimal varint of 4 x count, 4 x count bytes, with the count from the
//   first one), and for those its header, count, the offset of its id tail and whether that tail is
//   byte-identical to the previous payload's of the same call; the float columns of the payloads taken, cut
//   and concatenated column by column (bytes copied, NaN payloads included). The caller still checks the id
//   tails (protobuf's parser, in Python) where they change, and hands every payload not taken to the Python
//   path, so every tick gets the values the Python path gives.
// * heads(records, spans): each payload's header fields 1..3 (as cut_actors reads them), where its body
//   starts and whether the body is byte-identical to the previous payload's (the tls ticks whose lights did
//   not change).
// * decode_ego(records, spans, kinds): the ego payloads decoded into one column per field, as protobuf's
//   parser reads them, up to the first payload it does not take (anything unusual: see decode_ego_one); the
//   caller gives that one and the rest to the Python path.
//
// Both release the GIL while they walk (the caller keeps the bytes object alive).

#define PY_SSIZE_T_CLEAN
#include <Python.h>

#include <cstdint>
#include <cstring>
#include <vector>

namespace {

constexpr uint8_t kOpChannel = 0x04, kOpMessage = 0x05;
constexpr int kFloatColumns = 7;

uint64_t load_u64(const uint8_t* p) {
    uint64_t v;
    std::memcpy(&v, p, 8);
    return v;  // MCAP is little-endian, as is every platform drivelog builds on
}

uint16_t load_u16(const uint8_t* p) {
    uint16_t v;
    std::memcpy(&v, p, 2);
    return v;
}

// A varint at p (below end): its value and the position after it; false past the end or over 63 bits.
bool varint(const uint8_t*& p, const uint8_t* end, uint64_t& out) {
    uint64_t value = 0;
    for (int shift = 0; shift < 63; shift += 7) {
        if (p >= end) return false;
        uint8_t byte = *p++;
        value |= uint64_t(byte & 0x7F) << shift;
        if (byte < 0x80) {
            if (value >> 63) return false;
            out = value;
            return true;
        }
    }
    return false;
}

// A varint of up to 10 bytes (protobuf's limit), its value truncated to 64 bits as protobuf's parser does.
bool varint10(const uint8_t*& p, const uint8_t* end, uint64_t& out) {
    uint64_t value = 0;
    for (int i = 0; i < 10; ++i) {
        if (p >= end) return false;
        uint8_t byte = *p++;
        value |= uint64_t(byte & 0x7F) << (7 * i);
        if (byte < 0x80) {
            out = value;
            return true;
        }
    }
    return false;
}

int varint_bytes(uint64_t value, uint8_t* out) {
    int n = 0;
    while (value > 0x7F) {
        out[n++] = uint8_t((value & 0x7F) | 0x80);
        value >>= 7;
    }
    out[n++] = uint8_t(value);
    return n;
}

PyObject* walk(PyObject*, PyObject* args) {
    Py_buffer buf;
    if (!PyArg_ParseTuple(args, "y*", &buf)) return nullptr;
    const uint8_t* data = static_cast<const uint8_t*>(buf.buf);
    const Py_ssize_t size = buf.len;
    std::vector<int64_t> out;
    bool ok = true;
    Py_BEGIN_ALLOW_THREADS
    out.reserve(4096);
    Py_ssize_t pos = 0;
    while (pos < size) {
        if (size - pos < 9) { ok = false; break; }
        uint8_t opcode = data[pos];
        uint64_t length = load_u64(data + pos + 1);
        Py_ssize_t start = pos + 9;
        if (length > uint64_t(size - start)) { ok = false; break; }
        pos = start + Py_ssize_t(length);
        if (opcode == kOpMessage) {
            if (length < 22) { ok = false; break; }
            out.push_back(load_u16(data + start));
            out.push_back(start + 22);
            out.push_back(pos);
        } else if (opcode == kOpChannel) {
            ok = false;  // topics change inside the chunk: the Python walk keeps them in order
            break;
        }
    }
    Py_END_ALLOW_THREADS
    PyBuffer_Release(&buf);
    if (!ok) Py_RETURN_NONE;
    return PyBytes_FromStringAndSize(reinterpret_cast<const char*>(out.data()),
                                     Py_ssize_t(out.size() * sizeof(int64_t)));
}

struct Tick {
    int64_t episode = 0, step = 0, time_ns = 0, count = 0, sections = 0, tail = 0;
    bool fast = false;
};

// The header fields 1..3 leading the payload (any order, the last of a repeated one counts), as the Python
// header parse reads them; false for a varint it would not read the same way.
bool header(const uint8_t*& p, const uint8_t* end, Tick& t) {
    int64_t values[3] = {0, 0, 0};
    while (p < end) {
        uint8_t key = *p;
        if ((key & 7) || (key >> 3) < 1 || (key >> 3) > 3) break;
        ++p;
        uint64_t v;
        if (!varint(p, end, v)) return false;
        values[(key >> 3) - 1] = int64_t(v);
    }
    t.episode = values[0];
    t.step = values[1];
    t.time_ns = values[2];
    return true;
}

// ActorColumns.add's fast-path test of one payload; on success t holds what it would append.
bool cut_one(const uint8_t* begin, const uint8_t* end, const uint8_t* tags, Tick& t) {
    const uint8_t* p = begin;
    if (!header(p, end, t)) return false;
    uint64_t count = 0;
    if (end - p > 2 && p[0] == tags[0]) {
        const uint8_t* q = p + 1;
        uint64_t length;
        if (!varint(q, end, length)) return false;
        if (length > uint64_t(end - q)) return false;  // longer than the payload: and 7 x stride cannot wrap
        count = length / 4;
    }
    const uint8_t* sections = p;
    if (count) {
        uint8_t prefix[11];
        int n = varint_bytes(4 * count, prefix);
        uint64_t stride = 1 + n + 4 * count;
        if (uint64_t(end - p) < stride * kFloatColumns) return false;
        for (int k = 0; k < kFloatColumns; ++k) {
            const uint8_t* field = p + k * stride;
            if (field[0] != tags[k] || std::memcmp(field + 1, prefix, n) != 0) return false;
        }
        p += stride * kFloatColumns;
    }
    t.count = int64_t(count);
    t.sections = sections - begin;
    t.tail = p - begin;
    t.fast = true;
    return true;
}

PyObject* cut_actors(PyObject*, PyObject* args) {
    Py_buffer rec, spans_buf, tags_buf;
    if (!PyArg_ParseTuple(args, "y*y*y*", &rec, &spans_buf, &tags_buf)) return nullptr;
    if (tags_buf.len != kFloatColumns || spans_buf.len % (2 * sizeof(int64_t))) {
        PyBuffer_Release(&rec);
        PyBuffer_Release(&spans_buf);
        PyBuffer_Release(&tags_buf);
        PyErr_SetString(PyExc_ValueError, "cut_actors: 7 tags and int64 (start, end) pairs expected");
        return nullptr;
    }
    const uint8_t* data = static_cast<const uint8_t*>(rec.buf);
    const int64_t* spans = static_cast<const int64_t*>(spans_buf.buf);
    const uint8_t* tags = static_cast<const uint8_t*>(tags_buf.buf);
    const Py_ssize_t n = spans_buf.len / Py_ssize_t(2 * sizeof(int64_t));
    std::vector<Tick> ticks(static_cast<size_t>(n));
    std::vector<int64_t> meta;       // per payload: episode, step, time, count, tail offset, fast, same tail
    std::vector<float> floats;        // column-major over the payloads taken
    bool bad_span = false;
    Py_BEGIN_ALLOW_THREADS
    int64_t total = 0;
    for (Py_ssize_t i = 0; i < n; ++i) {
        int64_t s = spans[2 * i], e = spans[2 * i + 1];
        if (s < 0 || e < s || e > rec.len) { bad_span = true; break; }
        if (cut_one(data + s, data + e, tags, ticks[size_t(i)])) total += ticks[size_t(i)].count;
    }
    if (!bad_span) {
        meta.resize(size_t(n) * 7);
        floats.resize(size_t(total) * kFloatColumns);
        int64_t row = 0;
        const uint8_t* last_tail = nullptr;
        int64_t last_len = -1;
        for (Py_ssize_t i = 0; i < n; ++i) {
            const Tick& t = ticks[size_t(i)];
            int64_t* m = &meta[size_t(i) * 7];
            m[0] = t.episode; m[1] = t.step; m[2] = t.time_ns; m[3] = t.count; m[4] = t.tail; m[5] = t.fast;
            m[6] = 0;
            if (!t.fast) { last_tail = nullptr; last_len = -1; continue; }
            const uint8_t* payload = data + spans[2 * i];
            const uint8_t* tail = payload + t.tail;
            int64_t tail_len = spans[2 * i + 1] - spans[2 * i] - t.tail;
            m[6] = last_tail && tail_len == last_len && std::memcmp(tail, last_tail, size_t(tail_len)) == 0;
            last_tail = tail;
            last_len = tail_len;
            if (t.count) {
                const uint8_t* p = payload + t.sections;
                uint8_t prefix[11];
                int64_t stride = 1 + varint_bytes(uint64_t(4 * t.count), prefix) + 4 * t.count;
                for (int k = 0; k < kFloatColumns; ++k)
                    std::memcpy(&floats[size_t(k * total + row)], p + k * stride + (stride - 4 * t.count),
                                size_t(4 * t.count));
                row += t.count;
            }
        }
    }
    Py_END_ALLOW_THREADS
    PyBuffer_Release(&rec);
    PyBuffer_Release(&spans_buf);
    PyBuffer_Release(&tags_buf);
    if (bad_span) {
        PyErr_SetString(PyExc_ValueError, "cut_actors: a span outside the records");
        return nullptr;
    }
    PyObject* m = PyBytes_FromStringAndSize(reinterpret_cast<const char*>(meta.data()),
                                            Py_ssize_t(meta.size() * sizeof(int64_t)));
    PyObject* f = PyBytes_FromStringAndSize(reinterpret_cast<const char*>(floats.data()),
                                            Py_ssize_t(floats.size() * sizeof(float)));
    if (!m || !f) {
        Py_XDECREF(m);
        Py_XDECREF(f);
        return nullptr;
    }
    return Py_BuildValue("(NN)", m, f);
}

// ------------------------------------------------------------------------------------------- tls headers
PyObject* heads(PyObject*, PyObject* args) {
    Py_buffer rec, spans_buf;
    if (!PyArg_ParseTuple(args, "y*y*", &rec, &spans_buf)) return nullptr;
    if (spans_buf.len % (2 * sizeof(int64_t))) {
        PyBuffer_Release(&rec);
        PyBuffer_Release(&spans_buf);
        PyErr_SetString(PyExc_ValueError, "heads: int64 (start, end) pairs expected");
        return nullptr;
    }
    const uint8_t* data = static_cast<const uint8_t*>(rec.buf);
    const int64_t* spans = static_cast<const int64_t*>(spans_buf.buf);
    const Py_ssize_t n = spans_buf.len / Py_ssize_t(2 * sizeof(int64_t));
    std::vector<int64_t> meta(static_cast<size_t>(n) * 6);
    bool bad_span = false;
    Py_BEGIN_ALLOW_THREADS
    const uint8_t* last = nullptr;
    int64_t last_len = -1;
    for (Py_ssize_t i = 0; i < n; ++i) {
        int64_t s = spans[2 * i], e = spans[2 * i + 1];
        if (s < 0 || e < s || e > rec.len) { bad_span = true; break; }
        const uint8_t* p = data + s;
        Tick t;
        int64_t* m = &meta[size_t(i) * 6];
        bool ok = header(p, data + e, t);
        m[0] = t.episode; m[1] = t.step; m[2] = t.time_ns; m[3] = p - (data + s); m[4] = ok; m[5] = 0;
        if (!ok) { last = nullptr; last_len = -1; continue; }
        int64_t len = (data + e) - p;
        m[5] = last && len == last_len && std::memcmp(p, last, size_t(len)) == 0;
        last = p;
        last_len = len;
    }
    Py_END_ALLOW_THREADS
    PyBuffer_Release(&rec);
    PyBuffer_Release(&spans_buf);
    if (bad_span) {
        PyErr_SetString(PyExc_ValueError, "heads: a span outside the records");
        return nullptr;
    }
    return PyBytes_FromStringAndSize(reinterpret_cast<const char*>(meta.data()),
                                     Py_ssize_t(meta.size() * sizeof(int64_t)));
}

// ---------------------------------------------------------------------------------------------- ego records
// One column per field of the message, in field-number order; kinds[k] says how field k + 1 is stored.
enum Kind : uint8_t { kDouble = 1, kString = 2, kU32 = 3, kU64 = 4, kI32 = 5, kI64 = 6, kBool = 7, kFloats = 8 };

struct EgoColumn {
    uint8_t kind = 0;
    std::vector<uint8_t> values;   // 8 bytes per row (double, int64) or 1 (bool)
    std::vector<int32_t> offsets;  // strings and float lists: n + 1 offsets (bytes or floats)
    std::vector<uint8_t> data;     // strings: the bytes; float lists: the float32s
};

struct EgoRow {
    uint64_t scalar[64];
    const uint8_t* text[64];
    uint64_t text_len[64];
};

// One ego payload as protobuf's parser reads a proto3 message of these kinds: the last of a repeated scalar
// counts, absent fields are 0 / "" / empty, float lists take packed and unpacked pieces in order, unknown
// fields are skipped. False for anything where the Python path might differ or raise (a known field with
// another wire type, groups, a string that is not plain ASCII, a value the store's column type cannot hold).
bool decode_ego_one(const uint8_t* p, const uint8_t* end, const uint8_t* kinds, int fields, EgoRow& row,
                    std::vector<float>& floats) {
    for (int k = 0; k < fields; ++k) {
        row.scalar[k] = 0;
        row.text[k] = nullptr;
        row.text_len[k] = 0;
    }
    while (p < end) {
        uint64_t key;
        if (!varint(p, end, key)) return false;
        uint64_t number = key >> 3;
        int wire = int(key & 7);
        if (number == 0) return false;
        uint8_t kind = number <= uint64_t(fields) ? kinds[number - 1] : 0;
        if (kind == 0) {  // unknown field: skip it
            uint64_t skip;
            if (wire == 0) {
                if (!varint(p, end, skip)) return false;
            } else if (wire == 1) {
                if (end - p < 8) return false;
                p += 8;
            } else if (wire == 5) {
                if (end - p < 4) return false;
                p += 4;
            } else if (wire == 2) {
                if (!varint(p, end, skip) || skip > uint64_t(end - p)) return false;
                p += skip;
            } else {
                return false;
            }
            continue;
        }
        size_t k = size_t(number - 1);
        if (kind == kDouble) {
            if (wire != 1 || end - p < 8) return false;
            std::memcpy(&row.scalar[k], p, 8);
            p += 8;
        } else if (kind == kString) {
            uint64_t len;
            if (wire != 2 || !varint(p, end, len) || len > uint64_t(end - p)) return false;
            for (uint64_t i = 0; i < len; ++i)
                if (p[i] >= 0x80) return false;
            row.text[k] = p;
            row.text_len[k] = len;
            p += len;
        } else if (kind == kFloats) {
            if (wire == 2) {
                uint64_t len;
                if (!varint(p, end, len) || len > uint64_t(end - p) || len % 4) return false;
                size_t at = floats.size();
                floats.resize(at + len / 4);
                std::memcpy(floats.data() + at, p, len);
                p += len;
            } else if (wire == 5) {
                if (end - p < 4) return false;
                float f;
                std::memcpy(&f, p, 4);
                floats.push_back(f);
                p += 4;
            } else {
                return false;
            }
        } else {
            uint64_t v;
            if (wire != 0 || !varint10(p, end, v)) return false;
            if (kind == kU32) {
                v = uint32_t(v);
                if (v >> 31) return false;  // the store's int32 column cannot hold it: Python's error
            } else if (kind == kU64) {
                if (v >> 63) return false;
            } else if (kind == kI32) {
                v = uint64_t(int64_t(int32_t(uint32_t(v))));
            } else if (kind == kBool) {
                v = v != 0;
            }
            row.scalar[k] = v;
        }
    }
    return true;
}

PyObject* decode_ego(PyObject*, PyObject* args) {
    Py_buffer rec, spans_buf, kinds_buf;
    if (!PyArg_ParseTuple(args, "y*y*y*", &rec, &spans_buf, &kinds_buf)) return nullptr;
    const int fields = int(kinds_buf.len);
    if (fields < 1 || fields > 64 || spans_buf.len % (2 * sizeof(int64_t))) {
        PyBuffer_Release(&rec);
        PyBuffer_Release(&spans_buf);
        PyBuffer_Release(&kinds_buf);
        PyErr_SetString(PyExc_ValueError, "decode_ego: 1 to 64 kinds and int64 (start, end) pairs expected");
        return nullptr;
    }
    const uint8_t* data = static_cast<const uint8_t*>(rec.buf);
    const int64_t* spans = static_cast<const int64_t*>(spans_buf.buf);
    const uint8_t* kinds = static_cast<const uint8_t*>(kinds_buf.buf);
    const Py_ssize_t n = spans_buf.len / Py_ssize_t(2 * sizeof(int64_t));
    std::vector<EgoColumn> columns(static_cast<size_t>(fields));
    Py_ssize_t taken = 0;
    bool bad_span = false;
    // the int32 offsets of string and float columns hold at most the records' size: past 2 GiB, Python reads
    const Py_ssize_t limit = rec.len > Py_ssize_t(INT32_MAX) ? 0 : n;
    Py_BEGIN_ALLOW_THREADS
    for (int k = 0; k < fields; ++k) {
        EgoColumn& c = columns[size_t(k)];
        c.kind = kinds[k];
        if (c.kind == kString || c.kind == kFloats) c.offsets.push_back(0);
        c.values.reserve(size_t(n) * 8);
    }
    EgoRow row;
    std::vector<float> floats;
    for (; taken < limit; ++taken) {
        int64_t s = spans[2 * taken], e = spans[2 * taken + 1];
        if (s < 0 || e < s || e > rec.len) { bad_span = true; break; }
        floats.clear();
        if (!decode_ego_one(data + s, data + e, kinds, fields, row, floats)) break;
        for (int k = 0; k < fields; ++k) {
            EgoColumn& c = columns[size_t(k)];
            if (c.kind == kString) {
                c.data.insert(c.data.end(), row.text[k], row.text[k] + row.text_len[k]);
                c.offsets.push_back(int32_t(c.data.size()));
            } else if (c.kind == kFloats) {
                const uint8_t* f = reinterpret_cast<const uint8_t*>(floats.data());
                c.data.insert(c.data.end(), f, f + floats.size() * 4);
                c.offsets.push_back(int32_t(c.data.size() / 4));
            } else if (c.kind == kBool) {
                c.values.push_back(uint8_t(row.scalar[k]));
            } else if (c.kind != 0) {
                const uint8_t* v = reinterpret_cast<const uint8_t*>(&row.scalar[k]);
                c.values.insert(c.values.end(), v, v + 8);
            }
        }
    }
    Py_END_ALLOW_THREADS
    PyBuffer_Release(&rec);
    PyBuffer_Release(&spans_buf);
    PyBuffer_Release(&kinds_buf);
    if (bad_span) {
        PyErr_SetString(PyExc_ValueError, "decode_ego: a span outside the records");
        return nullptr;
    }
    PyObject* out = PyList_New(fields);
    if (!out) return nullptr;
    for (int k = 0; k < fields; ++k) {
        const EgoColumn& c = columns[size_t(k)];
        PyObject* item;
        if (c.kind == kString || c.kind == kFloats) {
            // PyBytes_FromStringAndSize, not "y#": an empty vector's data() may be null (then "y#" gives None)
            item = Py_BuildValue("(NN)",
                                 PyBytes_FromStringAndSize(reinterpret_cast<const char*>(c.offsets.data()),
                                                           Py_ssize_t(c.offsets.size() * 4)),
                                 PyBytes_FromStringAndSize(reinterpret_cast<const char*>(c.data.data()),
                                                           Py_ssize_t(c.data.size())));
        } else {
            item = PyBytes_FromStringAndSize(reinterpret_cast<const char*>(c.values.data()),
                                             Py_ssize_t(c.values.size()));
        }
        if (!item) {
            Py_DECREF(out);
            return nullptr;
        }
        PyList_SET_ITEM(out, k, item);
    }
    return Py_BuildValue("(nN)", taken, out);
}

PyMethodDef methods[] = {
    {"walk", walk, METH_VARARGS,
     "walk(records) -> bytes of int64 (channel id, start, end) per message, or None (read it in Python)."},
    {"cut_actors", cut_actors, METH_VARARGS,
     "cut_actors(records, spans, tags) -> (int64 meta: episode, step, time, count, tail, fast, same tail; "
     "float32 columns)."},
    {"heads", heads, METH_VARARGS,
     "heads(records, spans) -> int64 per payload: episode, step, time, body offset, read, body same as the "
     "previous payload's."},
    {"decode_ego", decode_ego, METH_VARARGS,
     "decode_ego(records, spans, kinds) -> (payloads taken, one column per field: bytes, or (offsets, data))."},
    {nullptr, nullptr, 0, nullptr},
};

PyModuleDef module = {PyModuleDef_HEAD_INIT, "_chunkwalk", "The indexer's per-message work on a chunk, in C++.",
                      -1, methods};

}  // namespace

PyMODINIT_FUNC PyInit__chunkwalk(void) { return PyModule_Create(&module); }
