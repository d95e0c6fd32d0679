#include "params.h"
#include "hal.h"
#include "proto/link.h"

namespace {
struct Header {
    uint16_t magic;
    uint8_t layout;
    uint8_t count;
    uint32_t schema_hash;
};
const uint16_t IMAGE_VALUES = sizeof(Header);
const uint16_t IMAGE_TABLE = sizeof(Header) + 4 * PROTO_PARAM_COUNT;
const uint16_t IMAGE_CRC = IMAGE_TABLE + 4 * PARAMS_TABLE_WORDS;
const int32_t TABLE_LIMIT = 500L << 22;  // FuzzyQ::set_consequent's +-500 in FXQ_A
}  // namespace

__attribute__((noinline)) float Params::get(uint8_t id) const { return id < PROTO_PARAM_COUNT ? v[id] : 0.0f; }
int32_t Params::get_int(uint8_t id) const { return fx::f32_int(get(id)); }

void Params::load_defaults() {
    for (uint8_t i = 0; i < PROTO_PARAM_COUNT; i++) v[i] = proto_param_default(i);
}

static uint16_t image_crc(const Header& h, const float* vals, const int32_t* table) {
    uint16_t crc = proto_crc16((const uint8_t*)&h, sizeof h, PROTO_CRC_INIT);
    crc = proto_crc16((const uint8_t*)vals, 4 * PROTO_PARAM_COUNT, crc);
    return proto_crc16((const uint8_t*)table, 4 * PARAMS_TABLE_WORDS, crc);
}


bool Params::load_eeprom(int32_t table[PARAMS_TABLE_WORDS]) {
    Header h;
    hal::eeprom_read(PARAMS_EEPROM_ADDR, &h, sizeof h);
    load_defaults();
    if (h.magic != PARAMS_MAGIC) {
        // An erased EEPROM reads 0xFF everywhere; anything else without our magic is someone else's data.
        source = (h.magic == 0xFFFFu && h.layout == 0xFF) ? PROTO_PARAM_SOURCE_DEFAULTS_BLANK
                                                          : PROTO_PARAM_SOURCE_DEFAULTS_CORRUPT;
        return false;
    }
    if (h.layout != PARAMS_LAYOUT_VERSION || h.schema_hash != PROTO_SCHEMA_HASH || h.count != PROTO_PARAM_COUNT) {
        source = PROTO_PARAM_SOURCE_DEFAULTS_OLD_VERSION;
        return false;
    }
    // Read straight into the values and the table (no image buffer on the stack: setup() is inlined into
    // main(), so its frame would hold the stack down for the whole run); the caller puts its built-in table
    // back if the image is refused.
    uint16_t crc;
    hal::eeprom_read(PARAMS_EEPROM_ADDR + IMAGE_VALUES, v, sizeof v);
    hal::eeprom_read(PARAMS_EEPROM_ADDR + IMAGE_TABLE, table, 4 * PARAMS_TABLE_WORDS);
    hal::eeprom_read(PARAMS_EEPROM_ADDR + IMAGE_CRC, &crc, sizeof crc);
    bool good = crc == image_crc(h, v, table);
    // A good CRC over a value the schema or the core refuses (written by a buggy build) is corrupt too: all or
    // nothing.
    for (uint8_t i = 0; good && i < PROTO_PARAM_COUNT; i++) good = proto_param_check(i, v[i], false) == 0;
    for (uint8_t i = 0; good && i < PARAMS_TABLE_WORDS; i++) good = table[i] <= TABLE_LIMIT && table[i] >= -TABLE_LIMIT;
    if (!good) {
        load_defaults();
        source = PROTO_PARAM_SOURCE_DEFAULTS_CORRUPT;
        return false;
    }
    source = PROTO_PARAM_SOURCE_EEPROM;
    return true;
}

bool Params::save_eeprom(const int32_t table[PARAMS_TABLE_WORDS]) const {
    Header h;
    h.magic = PARAMS_MAGIC;
    h.layout = PARAMS_LAYOUT_VERSION;
    h.count = PROTO_PARAM_COUNT;
    h.schema_hash = PROTO_SCHEMA_HASH;
    uint16_t crc = image_crc(h, v, table);
    // CRC last: a power cut mid-write leaves a CRC mismatch, never a half-new image taken as good.
    return hal::eeprom_write(PARAMS_EEPROM_ADDR + IMAGE_VALUES, v, 4 * PROTO_PARAM_COUNT) &&
           hal::eeprom_write(PARAMS_EEPROM_ADDR + IMAGE_TABLE, table, 4 * PARAMS_TABLE_WORDS) &&
           hal::eeprom_write(PARAMS_EEPROM_ADDR, &h, sizeof h) &&
           hal::eeprom_write(PARAMS_EEPROM_ADDR + IMAGE_CRC, &crc, sizeof crc);
}
