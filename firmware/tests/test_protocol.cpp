// Host unit tests of the LED-controller protocol core (led_controller/protocol.c).
// Built and run by `make -C firmware check`; exit status 0 when all pass.
// Every command, every malformed form, CRC errors, overlong lines, retries,
// the watchdog and the trigger pulse are exercised through proto_feed(), the
// same entry point the firmware's main loop uses.
#include "protocol.h"

#include <cstdio>
#include <cstring>
#include <string>
#include <vector>

static int g_failed = 0, g_checks = 0;

static std::string show(const std::string &s) { return '"' + s + '"'; }
static std::string show(size_t v) { return std::to_string(v); }

#define CHECK(cond)                                                                \
    do {                                                                           \
        g_checks++;                                                                \
        if (!(cond)) {                                                             \
            g_failed++;                                                            \
            std::fprintf(stderr, "%s:%d: CHECK(%s) failed\n", __FILE__, __LINE__, #cond); \
        }                                                                          \
    } while (0)

#define CHECK_EQ(a, b)                                                             \
    do {                                                                           \
        g_checks++;                                                                \
        auto va = (a);                                                             \
        auto vb = (b);                                                             \
        if (!(va == vb)) {                                                         \
            g_failed++;                                                            \
            std::fprintf(stderr, "%s:%d: %s == %s failed:\n  got:  %s\n  want: %s\n", \
                         __FILE__, __LINE__, #a, #b, show(va).c_str(), show(vb).c_str());                                                  \
        }                                                                          \
    } while (0)

static std::string hex2(unsigned v)
{
    char b[3];
    std::snprintf(b, sizeof b, "%02X", v & 0xFFu);
    return b;
}

static std::string frame(const std::string &text)
{
    return text + "*" + hex2(proto_crc8(text.data(), (uint8_t)text.size())) + "\n";
}

// Feed raw bytes; return all replies (each checked for its own CRC), CRC part stripped.
static std::vector<std::string> feed_raw(proto_t &p, const std::string &bytes, uint32_t now)
{
    std::vector<std::string> replies;
    char out[PROTO_REPLY_MAX];
    for (unsigned char c : bytes) {
        uint8_t n = proto_feed(&p, c, now, out);
        if (!n) continue;
        std::string r(out, n);
        bool framed = n >= 4 && r[n - 1] == '\n' && r[n - 4] == '*';
        CHECK(framed);
        if (!framed) { replies.push_back(r); continue; }
        std::string text = r.substr(0, n - 4);
        CHECK_EQ(r.substr(n - 3, 2), hex2(proto_crc8(text.data(), (uint8_t)text.size())));
        replies.push_back(text);
    }
    return replies;
}

static std::string cmd(proto_t &p, const std::string &text, uint32_t now = 0)
{
    auto r = feed_raw(p, frame(text), now);
    CHECK_EQ(r.size(), (size_t)1);
    return r.empty() ? std::string() : r[0];
}

static std::string levels_hex(const proto_t &p)
{
    std::string s;
    for (int i = 0; i < PROTO_CHANNELS; i++) s += hex2(p.level[i]);
    return s;
}

static void test_crc8()
{
    // CRC-8/SMBUS check value
    CHECK(proto_crc8("123456789", 9) == 0xF4);
    CHECK(proto_crc8("", 0) == 0x00);
}

static void test_id_and_ping()
{
    proto_t p;
    proto_init(&p, "RLC-TEST", 0);
    CHECK_EQ(cmd(p, "0 ID"), std::string("0 OK ID relief-led " PROTO_VERSION
                                         " proto=1 ch=28 ring=24 strips=4 wdog=2000"
                                         " caps=ring,strips,trigger,watchdog serial=RLC-TEST"));
    CHECK_EQ(cmd(p, "1 id"), std::string("1 OK ID relief-led " PROTO_VERSION
                                         " proto=1 ch=28 ring=24 strips=4 wdog=2000"
                                         " caps=ring,strips,trigger,watchdog serial=RLC-TEST"));
    CHECK_EQ(cmd(p, "2 PING"), std::string("2 OK PING"));
    CHECK_EQ(cmd(p, "3 PING extra"), std::string("3 ERR E_ARG takes no arguments"));
    CHECK_EQ(cmd(p, "4 ID 1"), std::string("4 ERR E_ARG takes no arguments"));
}

static void test_only_set_off_state()
{
    proto_t p;
    proto_init(&p, "x", 0);
    p.outputs_dirty = 0;
    CHECK_EQ(cmd(p, "10 SET 0 10"), std::string("10 OK SET 0 10"));
    CHECK_EQ(cmd(p, "11 SET 27 255"), std::string("11 OK SET 27 255"));
    CHECK(p.outputs_dirty == 1);
    CHECK(p.level[0] == 10 && p.level[27] == 255);
    CHECK_EQ(cmd(p, "12 STATE"), "12 OK STATE 0A" + std::string(52, '0') + "FF");
    CHECK_EQ(cmd(p, "13 ONLY 5 128"), std::string("13 OK ONLY 5 128"));
    CHECK_EQ(levels_hex(p), std::string(10, '0') + "80" + std::string(44, '0'));
    CHECK_EQ(cmd(p, "14 only  7   1"), std::string("14 OK ONLY 7 1"));  // runs of spaces
    CHECK(p.level[5] == 0 && p.level[7] == 1);
    CHECK_EQ(cmd(p, "15 ONLY 7 0"), std::string("15 OK ONLY 7 0"));
    CHECK_EQ(levels_hex(p), std::string(56, '0'));
    cmd(p, "16 SET 3 9");
    CHECK_EQ(cmd(p, "17 OFF"), std::string("17 OK OFF"));
    CHECK_EQ(levels_hex(p), std::string(56, '0'));
    CHECK_EQ(cmd(p, "18 OFF now"), std::string("18 ERR E_ARG takes no arguments"));
}

static void test_argument_errors()
{
    proto_t p;
    proto_init(&p, "x", 0);
    CHECK_EQ(cmd(p, "1 SET 28 1"), std::string("1 ERR E_RANGE channel must be 0..27"));
    CHECK_EQ(cmd(p, "2 ONLY 0 256"), std::string("2 ERR E_RANGE level must be 0..255"));
    CHECK_EQ(cmd(p, "3 SET 1"), std::string("3 ERR E_ARG needs CHANNEL LEVEL"));
    CHECK_EQ(cmd(p, "4 SET 1 2 3"), std::string("4 ERR E_ARG needs CHANNEL LEVEL"));
    CHECK_EQ(cmd(p, "5 SET a 2"), std::string("5 ERR E_ARG CHANNEL and LEVEL must be decimal numbers"));
    CHECK_EQ(cmd(p, "6 SET -1 2"), std::string("6 ERR E_ARG CHANNEL and LEVEL must be decimal numbers"));
    CHECK_EQ(cmd(p, "7 SET 1 99999"), std::string("7 ERR E_ARG CHANNEL and LEVEL must be decimal numbers"));
    CHECK_EQ(cmd(p, "8 SET 1 123456"), std::string("8 ERR E_ARG CHANNEL and LEVEL must be decimal numbers"));
    CHECK_EQ(cmd(p, "9 SET 1 2.5"), std::string("9 ERR E_ARG CHANNEL and LEVEL must be decimal numbers"));
    CHECK_EQ(cmd(p, "10 A B C D E"), std::string("10 ERR E_ARG too many arguments"));
    CHECK_EQ(cmd(p, "11 FLASH"), std::string("11 ERR E_CMD unknown command"));
    CHECK_EQ(cmd(p, "12 SETX 1 1"), std::string("12 ERR E_CMD unknown command"));
    CHECK_EQ(cmd(p, "13 "), std::string("13 ERR E_CMD empty command"));
    CHECK_EQ(cmd(p, "14 TRIG"), std::string("14 ERR E_ARG needs MILLISECONDS"));
    CHECK_EQ(cmd(p, "15 WDOG x"), std::string("15 ERR E_ARG MILLISECONDS must be a decimal number"));
    CHECK_EQ(levels_hex(p), std::string(56, '0'));  // no error changed a light
    CHECK(p.n_err == 15 && p.n_exec == 0);
}

static void test_framing_errors()
{
    proto_t p;
    proto_init(&p, "x", 0);
    const std::string no_crc = "- ERR E_FRAME line must end with *HH (CRC-8)";
    CHECK_EQ(feed_raw(p, "1 ID\n", 0).at(0), no_crc);
    CHECK_EQ(feed_raw(p, "1 ID*\n", 0).at(0), no_crc);
    CHECK_EQ(feed_raw(p, "1 ID*4\n", 0).at(0), no_crc);
    CHECK_EQ(feed_raw(p, "1 ID*123\n", 0).at(0), no_crc);
    CHECK_EQ(feed_raw(p, "1 ID*G0\n", 0).at(0), std::string("- ERR E_FRAME CRC must be two hex digits"));
    CHECK_EQ(feed_raw(p, std::string("1 I\x01D*00\n"), 0).at(0), std::string("- ERR E_FRAME non-printable byte"));
    CHECK_EQ(feed_raw(p, std::string("1 \xC3\xA9*00\n"), 0).at(0), std::string("- ERR E_FRAME non-printable byte"));
    const std::string bad_seq = "- ERR E_FRAME sequence number must be 0..255 followed by a space";
    CHECK_EQ(cmd(p, "ID"), bad_seq);
    CHECK_EQ(cmd(p, "256 ID"), bad_seq);
    CHECK_EQ(cmd(p, "1000 ID"), bad_seq);
    CHECK_EQ(cmd(p, "x1 ID"), bad_seq);
    CHECK_EQ(cmd(p, "12"), bad_seq);
    CHECK_EQ(cmd(p, " 1 ID"), bad_seq);
    // empty lines and CR are ignored (human at a terminal)
    CHECK(feed_raw(p, "\n\r\n", 0).empty());
    CHECK_EQ(feed_raw(p, "5 PING*" + hex2(proto_crc8("5 PING", 6)) + "\r\n", 0).at(0), std::string("5 OK PING"));
    // lowercase CRC digits are accepted
    std::string lc = hex2(proto_crc8("6 PING", 6));
    for (auto &c : lc) c = (char)std::tolower((unsigned char)c);
    CHECK_EQ(feed_raw(p, "6 PING*" + lc + "\n", 0).at(0), std::string("6 OK PING"));
}

static void test_crc_error()
{
    proto_t p;
    proto_init(&p, "x", 0);
    p.outputs_dirty = 0;
    std::string good = frame("3 ONLY 4 200");
    std::string bad = good;
    bad[7] = '5';  // "ONLY 5 200" with the CRC of "ONLY 4 200"
    auto r = feed_raw(p, bad, 0);
    CHECK_EQ(r.at(0), "- ERR E_CRC checksum mismatch, expected " + hex2(proto_crc8("3 ONLY 5 200", 12)));
    CHECK(p.n_crc == 1);
    CHECK_EQ(levels_hex(p), std::string(56, '0'));
    CHECK(p.outputs_dirty == 0);
    // the retry with the same seq is executed (the bad line was not recorded)
    CHECK_EQ(feed_raw(p, good, 0).at(0), std::string("3 OK ONLY 4 200"));
    CHECK(p.level[4] == 200 && p.n_exec == 1 && p.n_dup == 0);
}

static void test_overlong_line()
{
    proto_t p;
    proto_init(&p, "x", 0);
    std::string longline = frame("1 SET 1 1" + std::string(60, ' '));
    auto r = feed_raw(p, longline, 0);
    CHECK_EQ(r.size(), (size_t)1);
    CHECK_EQ(r.at(0), std::string("- ERR E_LONG line longer than 48 bytes"));
    CHECK(p.level[1] == 0);
    // exactly PROTO_LINE_MAX bytes is fine; the parser recovers on the next line
    std::string text = "2 SET 1 1";
    text += std::string(PROTO_LINE_MAX - 3 - text.size(), ' ');
    std::string f = frame(text);
    CHECK_EQ(f.size(), (size_t)PROTO_LINE_MAX + 1);
    CHECK_EQ(feed_raw(p, f, 0).at(0), std::string("2 OK SET 1 1"));
    // a huge line yields a single error, then normal service
    CHECK_EQ(feed_raw(p, std::string(1000, 'A') + "\n", 0).size(), (size_t)1);
    CHECK_EQ(cmd(p, "3 PING"), std::string("3 OK PING"));
}

static void test_retry_is_not_reapplied()
{
    proto_t p;
    proto_init(&p, "x", 0);
    cmd(p, "7 TRIG 20", 0);
    CHECK(p.n_trig == 1 && p.trigger_active);
    // host lost the ack and retries: same reply, no second pulse, no E_BUSY
    CHECK_EQ(cmd(p, "7 TRIG 20", 1), std::string("7 OK TRIG 20"));
    CHECK(p.n_trig == 1 && p.n_exec == 1 && p.n_dup == 1);
    // the same seq with a different body is a new command
    CHECK_EQ(cmd(p, "7 TRIG 30", 2), std::string("7 ERR E_BUSY trigger pulse in progress"));
    // a retried error gets the same error, not a fresh execution
    CHECK_EQ(cmd(p, "7 TRIG 30", 100), std::string("7 ERR E_BUSY trigger pulse in progress"));
    CHECK(p.n_dup == 2);
    cmd(p, "8 SET 2 50", 100);
    CHECK_EQ(cmd(p, "8 SET 2 50", 100), std::string("8 OK SET 2 50"));
    CHECK(p.n_exec == 2 && p.n_dup == 3);
    CHECK_EQ(cmd(p, "9 STAT", 100), std::string("9 OK STAT exec=3 dup=3 err=1 crc=0 wdt=0 trig=1 up=100"));
}

static void test_trigger()
{
    proto_t p;
    proto_init(&p, "x", 1000);
    CHECK_EQ(cmd(p, "1 TRIG 0", 1000), std::string("1 ERR E_RANGE pulse must be 1..1000 ms"));
    CHECK_EQ(cmd(p, "2 TRIG 1001", 1000), std::string("2 ERR E_RANGE pulse must be 1..1000 ms"));
    CHECK_EQ(cmd(p, "3 TRIG 25", 1000), std::string("3 OK TRIG 25"));
    CHECK(p.trigger_active);
    proto_tick(&p, 1025);
    CHECK(p.trigger_active);
    CHECK_EQ(cmd(p, "31 TRIG 5", 1025), std::string("31 ERR E_BUSY trigger pulse in progress"));
    proto_tick(&p, 1026);
    CHECK(!p.trigger_active);
    CHECK_EQ(cmd(p, "4 TRIG 1000", 1030), std::string("4 OK TRIG 1000"));
    // wrap-safe time: the pulse ends 1000 ms later across the 32-bit wrap
    proto_init(&p, "x", 0xFFFFFF00u);
    cmd(p, "5 TRIG 1000", 0xFFFFFF00u);
    proto_tick(&p, 0xFFFFFF00u + 1000u);
    CHECK(p.trigger_active);
    proto_tick(&p, 0xFFFFFF00u + 1001u);
    CHECK(!p.trigger_active);
}

static void test_watchdog()
{
    proto_t p;
    proto_init(&p, "x", 0);
    CHECK_EQ(cmd(p, "1 WDOG 49", 0), std::string("1 ERR E_RANGE watchdog must be 0 (off) or 50..60000 ms"));
    CHECK_EQ(cmd(p, "2 WDOG 60001", 0), std::string("2 ERR E_RANGE watchdog must be 0 (off) or 50..60000 ms"));
    CHECK_EQ(cmd(p, "3 WDOG 300", 0), std::string("3 OK WDOG 300"));
    cmd(p, "4 SET 26 90", 10);
    p.outputs_dirty = 0;
    CHECK(proto_tick(&p, 309) == 0 && p.level[26] == 90);
    cmd(p, "5 PING", 300);  // host activity restarts the silence timer
    CHECK(proto_tick(&p, 599) == 0 && p.level[26] == 90);
    CHECK(proto_tick(&p, 600) == 1);
    CHECK_EQ(levels_hex(p), std::string(56, '0'));
    CHECK(p.outputs_dirty == 1 && p.n_wdt == 1);
    CHECK(proto_tick(&p, 5000) == 0 && p.n_wdt == 1);  // trips once
    // after a trip the retry cache is gone: resending "5 PING" executes again
    cmd(p, "5 PING", 5000);
    CHECK(p.n_dup == 0);
    // malformed lines are not host activity, CRC-valid errors are
    cmd(p, "6 SET 0 1", 6000);
    feed_raw(p, "garbage\n", 6250);
    CHECK(proto_tick(&p, 6300) == 1);
    cmd(p, "7 SET 0 1", 7000);
    cmd(p, "8 NOPE", 7250);
    CHECK(proto_tick(&p, 7300) == 0);
    // WDOG 0 disables
    cmd(p, "9 WDOG 0", 7300);
    CHECK(proto_tick(&p, 100000) == 0 && p.level[0] == 1);
    CHECK(cmd(p, "10 ID", 100000).find(" wdog=0 ") != std::string::npos);
}

static void test_power_on()
{
    proto_t p;
    proto_init(&p, "x", 0);
    CHECK(p.outputs_dirty == 1);
    CHECK_EQ(levels_hex(p), std::string(56, '0'));
    CHECK(p.watchdog_ms == PROTO_WDOG_DEFAULT);
}

int main()
{
    test_crc8();
    test_power_on();
    test_id_and_ping();
    test_only_set_off_state();
    test_argument_errors();
    test_framing_errors();
    test_crc_error();
    test_overlong_line();
    test_retry_is_not_reapplied();
    test_trigger();
    test_watchdog();
    std::printf("test_protocol: %d checks, %d failed\n", g_checks, g_failed);
    return g_failed ? 1 : 0;
}
