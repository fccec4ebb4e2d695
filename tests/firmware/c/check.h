/*
 * A minimal test harness: TEST(name) defines a test and registers it; CHECK* fail the
 * current test with file:line and the values. The runner (test_main.c) runs all, one by name,
 * or lists them (--list) so pytest can report each C test on its own.
 */
#ifndef CHECK_H
#define CHECK_H

#include <stdio.h>

typedef void (*test_fn_t)(void);
void check_register(const char *name, test_fn_t fn);
extern int check_failed;

#define TEST(name)                                                                       \
    static void name(void);                                                              \
    __attribute__((constructor)) static void register_##name(void) { check_register(#name, name); } \
    static void name(void)

#define CHECK(cond)                                                                      \
    do {                                                                                 \
        if (!(cond)) {                                                                   \
            printf("  %s:%d: CHECK(%s) failed\n", __FILE__, __LINE__, #cond);            \
            check_failed = 1;                                                            \
            return;                                                                      \
        }                                                                                \
    } while (0)

#define CHECK_EQ(a, b)                                                                   \
    do {                                                                                 \
        long long va_ = (long long)(a), vb_ = (long long)(b);                            \
        if (va_ != vb_) {                                                                \
            printf("  %s:%d: %s == %s failed: %lld != %lld\n", __FILE__, __LINE__, #a, #b, va_, vb_); \
            check_failed = 1;                                                            \
            return;                                                                      \
        }                                                                                \
    } while (0)

#define CHECK_NEAR(a, b, tol)                                                            \
    do {                                                                                 \
        double va_ = (double)(a), vb_ = (double)(b), t_ = (double)(tol);                 \
        if (va_ - vb_ > t_ || vb_ - va_ > t_) {                                          \
            printf("  %s:%d: |%s - %s| <= %s failed: %g vs %g\n", __FILE__, __LINE__, #a, #b, #tol, va_, vb_); \
            check_failed = 1;                                                            \
            return;                                                                      \
        }                                                                                \
    } while (0)

#endif /* CHECK_H */
