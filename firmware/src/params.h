// The firmware's parameters (table, defaults and ranges: proto/protocol_gen.h, from schema.toml) and their
// EEPROM image: a header (magic, layout version, schema hash, count), every value as float32, the fuzzy
// controller's initial consequents (27 FXQ_A words: CONSEQUENTS_SET, a learned table), CRC-16 over all.
// A blank, corrupt or other-schema EEPROM falls back to defaults (and the built-in table) and says why
// (param_source).
#ifndef BIKE_PARAMS_H
#define BIKE_PARAMS_H
#include <stdint.h>
#include "fixed.h"
#include "proto/protocol_gen.h"

#define PARAMS_EEPROM_ADDR 0
#define PARAMS_MAGIC 0x4B42u       // "BK"
#define PARAMS_LAYOUT_VERSION 2    // bump when the image layout (not the schema) changes (2: the consequents)
#define PARAMS_TABLE_WORDS 27      // the consequents a[9][3] in the image

class Params {
public:
    // No constructor (static instance, zero-initialized): setup() calls load_eeprom() before any use, which
    // sets every value and source.
    void load_defaults();
    // Reads the EEPROM image: true and source EEPROM if good (its consequents into table); else defaults,
    // table clobbered (the caller puts its built-in table back), and source says why.
    bool load_eeprom(int32_t table[PARAMS_TABLE_WORDS]);
    bool save_eeprom(const int32_t table[PARAMS_TABLE_WORDS]) const;  // write + verify
    float get(uint8_t id) const;   // out of line: one copy of the bounds check (a dozen callers)
    int32_t get_int(uint8_t id) const;  // an integer parameter's value, in integers
    void put(uint8_t id, float value) { if (id < PROTO_PARAM_COUNT) v[id] = value; }  // caller validated
    uint8_t source;                // PROTO_PARAM_SOURCE_*
private:
    float v[PROTO_PARAM_COUNT];
};

#endif
