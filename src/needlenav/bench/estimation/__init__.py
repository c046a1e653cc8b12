"""needlenav.bench.estimation"""
