"""Operations: what a long-running service needs beside its job (progress lines, supervision, status)."""
