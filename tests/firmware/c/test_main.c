#include <stdio.h>
#include <string.h>

#include "check.h"

#define MAX_TESTS 128

static struct {
    const char *name;
    test_fn_t fn;
} tests[MAX_TESTS];
static int n_tests;
int check_failed;

void check_register(const char *name, test_fn_t fn)
{
    if (n_tests < MAX_TESTS) {
        tests[n_tests].name = name;
        tests[n_tests].fn = fn;
        n_tests++;
    }
}

int main(int argc, char **argv)
{
    setvbuf(stdout, NULL, _IOLBF, 0);
    if (argc > 1 && strcmp(argv[1], "--list") == 0) {
        for (int i = 0; i < n_tests; i++) {
            printf("%s\n", tests[i].name);
        }
        return 0;
    }
    int ran = 0, failed = 0;
    for (int i = 0; i < n_tests; i++) {
        if (argc > 1 && strcmp(argv[1], tests[i].name) != 0) {
            continue;
        }
        check_failed = 0;
        tests[i].fn();
        ran++;
        failed += check_failed;
        printf("%s %s\n", check_failed ? "FAIL" : "ok  ", tests[i].name);
    }
    printf("%d tests, %d failed\n", ran, failed);
    return (ran == 0 || failed) ? 1 : 0;
}
