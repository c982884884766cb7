/* Error codes of the controller protocol: the one list. firmware/errors.csv publishes the same
 * codes with a meaning column (a test checks that the two agree). */
#ifndef PF_ERRORS_H
#define PF_ERRORS_H

/* X(code, NAME, "text sent after err:N") */
#define PF_ERROR_LIST(X)                                     \
    X(1, UNKNOWN_COMMAND, "unknown command")                 \
    X(2, BAD_SYNTAX, "bad syntax")                           \
    X(3, BAD_NUMBER, "bad number")                           \
    X(4, OUT_OF_RANGE, "out of range")                       \
    X(5, LINE_TOO_LONG, "line too long")                     \
    X(6, BAD_CHAR, "bad char")                               \
    X(7, BAD_CHECKSUM, "bad checksum")                       \
    X(8, BAD_TAG, "bad tag")                                 \
    X(9, NOT_HOMED, "not homed")                             \
    X(10, BUSY, "busy")                                      \
    X(11, UNKNOWN_KEY, "unknown key")                        \
    X(12, TABLE_FULL, "table full")                          \
    X(13, FLASH_FAILED, "flash failed")                      \
    X(14, HOME_FAILED, "home failed")                        \
    X(15, LOST_STEPS, "lost steps")                          \
    X(16, RX_OVERFLOW, "rx overflow")                        \
    X(17, ABORTED, "aborted")

enum pf_err {
    PF_OK = 0,
#define PF_ERR_ENUM(code, name, text) PF_ERR_##name = code,
    PF_ERROR_LIST(PF_ERR_ENUM)
#undef PF_ERR_ENUM
};

/* The text for a code, "" for an unknown one. */
const char *pf_err_text(int code);

#endif
