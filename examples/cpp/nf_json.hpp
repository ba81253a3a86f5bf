// nf_json.hpp - a minimal JSON writer and reader for the messages of `needlefuse stream`
// (protocol 1, docs/stream.md).  Header-only, C++17, no dependencies.
//
// Writer: numbers with %.17g (17 significant digits: the double is read back exactly;
// non-finite values are written as null, JSON has no NaN), strings as given (no escaping:
// the message types and keys are plain ASCII).
//
// Reader: one JSON object, at most kMaxDepth levels.  Nested objects and arrays are
// flattened into dotted keys ("needle.length_m", "wrench.0"), so a reply is one flat map of
// scalars.  Numbers are parsed with strtod (the "C" locale, the default of a C++ program),
// exact for the shortest round-trip digits the server writes.  Enough for these messages;
// not a general-purpose JSON library.
#pragma once

#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <map>
#include <string>

namespace nf {

struct Value {
    enum Kind { Null, Bool, Number, String } kind = Null;
    double number = 0.0;
    bool boolean = false;
    std::string text;
};

using Flat = std::map<std::string, Value>;

// ---- writer ---------------------------------------------------------------------------
inline void put_number(std::string& out, double v) {
    if (!std::isfinite(v)) {
        out += "null";
        return;
    }
    char buf[32];
    int n = std::snprintf(buf, sizeof buf, "%.17g", v);
    out.append(buf, static_cast<size_t>(n));
}

inline void put_key(std::string& out, const char* key) {
    if (out.size() > 1) out += ", ";
    out += '"';
    out += key;
    out += "\": ";
}

// An object under construction: Writer w; w.str("type", "ft"); w.num("time_s", t); ... w.done()
class Writer {
  public:
    Writer() { out_ = "{"; }
    Writer& str(const char* key, const char* value) {
        put_key(out_, key);
        out_ += '"';
        out_ += value;
        out_ += '"';
        return *this;
    }
    Writer& num(const char* key, double v) {
        put_key(out_, key);
        put_number(out_, v);
        return *this;
    }
    Writer& integer(const char* key, long long v) {
        put_key(out_, key);
        out_ += std::to_string(v);
        return *this;
    }
    Writer& nums(const char* key, const double* v, int n) {
        put_key(out_, key);
        out_ += '[';
        for (int i = 0; i < n; ++i) {
            if (i) out_ += ", ";
            put_number(out_, v[i]);
        }
        out_ += ']';
        return *this;
    }
    const std::string& done() {
        out_ += "}\n";
        return out_;
    }

  private:
    std::string out_;
};

// ---- reader ---------------------------------------------------------------------------
class Reader {
  public:
    static constexpr int kMaxDepth = 8;

    Reader(const char* s, size_t n) : p_(s), end_(s + n) {}

    // Parses one object into `out`; false (and `error`) if it is not one.
    bool object(Flat& out, std::string& error) {
        skip();
        if (p_ >= end_ || *p_ != '{') {
            error = "not an object";
            return false;
        }
        if (!value(out, "", 0)) {
            error = error_.empty() ? "not JSON" : error_;
            return false;
        }
        skip();
        if (p_ != end_) {
            error = "trailing characters";
            return false;
        }
        return true;
    }

  private:
    const char* p_;
    const char* end_;
    std::string error_;

    void skip() {
        while (p_ < end_ && (*p_ == ' ' || *p_ == '\n' || *p_ == '\r' || *p_ == '\t')) ++p_;
    }
    bool fail(const char* why) {
        if (error_.empty()) error_ = why;
        return false;
    }
    bool literal(const char* word) {
        const char* q = p_;
        for (; *word; ++word, ++q)
            if (q >= end_ || *q != *word) return false;
        p_ = q;
        return true;
    }
    static void utf8(std::string& s, unsigned cp) {
        if (cp < 0x80) {
            s += static_cast<char>(cp);
        } else if (cp < 0x800) {
            s += static_cast<char>(0xC0 | (cp >> 6));
            s += static_cast<char>(0x80 | (cp & 0x3F));
        } else if (cp < 0x10000) {
            s += static_cast<char>(0xE0 | (cp >> 12));
            s += static_cast<char>(0x80 | ((cp >> 6) & 0x3F));
            s += static_cast<char>(0x80 | (cp & 0x3F));
        } else {
            s += static_cast<char>(0xF0 | (cp >> 18));
            s += static_cast<char>(0x80 | ((cp >> 12) & 0x3F));
            s += static_cast<char>(0x80 | ((cp >> 6) & 0x3F));
            s += static_cast<char>(0x80 | (cp & 0x3F));
        }
    }
    bool hex4(unsigned& cp) {
        if (end_ - p_ < 4) return fail("short \\u escape");
        cp = 0;
        for (int i = 0; i < 4; ++i, ++p_) {
            char c = *p_;
            cp <<= 4;
            if (c >= '0' && c <= '9') cp |= static_cast<unsigned>(c - '0');
            else if (c >= 'a' && c <= 'f') cp |= static_cast<unsigned>(c - 'a' + 10);
            else if (c >= 'A' && c <= 'F') cp |= static_cast<unsigned>(c - 'A' + 10);
            else return fail("bad \\u escape");
        }
        return true;
    }
    bool string(std::string& s) {
        ++p_;  // the opening quote
        while (p_ < end_ && *p_ != '"') {
            char c = *p_++;
            if (c != '\\') {
                s += c;
                continue;
            }
            if (p_ >= end_) return fail("unterminated string");
            char e = *p_++;
            switch (e) {
                case '"': s += '"'; break;
                case '\\': s += '\\'; break;
                case '/': s += '/'; break;
                case 'b': s += '\b'; break;
                case 'f': s += '\f'; break;
                case 'n': s += '\n'; break;
                case 'r': s += '\r'; break;
                case 't': s += '\t'; break;
                case 'u': {
                    unsigned cp;
                    if (!hex4(cp)) return false;
                    if (cp >= 0xD800 && cp < 0xDC00 && end_ - p_ >= 6 && p_[0] == '\\' && p_[1] == 'u') {
                        p_ += 2;
                        unsigned lo;
                        if (!hex4(lo)) return false;
                        cp = 0x10000 + ((cp - 0xD800) << 10) + (lo - 0xDC00);
                    }
                    utf8(s, cp);
                    break;
                }
                default: return fail("bad escape");
            }
        }
        if (p_ >= end_) return fail("unterminated string");
        ++p_;  // the closing quote
        return true;
    }
    bool number(double& v) {
        const char* q = p_;
        while (q < end_ && (std::strchr("+-0123456789.eE", *q) != nullptr) && *q) ++q;
        std::string token(p_, q);
        char* stop = nullptr;
        v = std::strtod(token.c_str(), &stop);
        if (token.empty() || stop != token.c_str() + token.size()) return fail("bad number");
        p_ = q;
        return true;
    }
    bool value(Flat& out, const std::string& key, int depth) {
        skip();
        if (p_ >= end_) return fail("unexpected end");
        char c = *p_;
        if (c == '{' || c == '[') {
            if (depth >= kMaxDepth) return fail("nested too deeply");
            bool obj = c == '{';
            ++p_;
            skip();
            char close = obj ? '}' : ']';
            if (p_ < end_ && *p_ == close) {
                ++p_;
                return true;
            }
            for (int i = 0;; ++i) {
                skip();
                std::string sub = key.empty() ? "" : key + ".";
                if (obj) {
                    if (p_ >= end_ || *p_ != '"') return fail("expected a key");
                    std::string name;
                    if (!string(name)) return false;
                    skip();
                    if (p_ >= end_ || *p_ != ':') return fail("expected ':'");
                    ++p_;
                    sub += name;
                } else {
                    sub += std::to_string(i);
                }
                if (!value(out, sub, depth + 1)) return false;
                skip();
                if (p_ < end_ && *p_ == ',') {
                    ++p_;
                    continue;
                }
                if (p_ < end_ && *p_ == close) {
                    ++p_;
                    return true;
                }
                return fail("expected ',' or a closing bracket");
            }
        }
        Value v;
        if (c == '"') {
            v.kind = Value::String;
            if (!string(v.text)) return false;
        } else if (literal("null")) {
            v.kind = Value::Null;
        } else if (literal("true")) {
            v.kind = Value::Bool;
            v.boolean = true;
        } else if (literal("false")) {
            v.kind = Value::Bool;
        } else {
            v.kind = Value::Number;
            if (!number(v.number)) return false;
        }
        out[key] = std::move(v);
        return true;
    }
};

// The number at `key` (NaN for null or a missing key).
inline double number(const Flat& m, const std::string& key) {
    auto it = m.find(key);
    if (it == m.end() || it->second.kind != Value::Number) return std::nan("");
    return it->second.number;
}

inline std::string text(const Flat& m, const std::string& key) {
    auto it = m.find(key);
    return it == m.end() || it->second.kind != Value::String ? std::string() : it->second.text;
}

}  // namespace nf
