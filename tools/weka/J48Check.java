// Train Weka's J48 on one ARFF file, print the tree, its size, the build time and the
// class distribution (full double precision) for every instance of a second ARFF file.
// Run with Java 11+ as a single-file program:
//   java -cp <weka classpath> tools/weka/J48Check.java train.arff test.arff [J48 options...]
import weka.classifiers.trees.J48;
import weka.core.Instances;
import weka.core.Utils;
import weka.core.converters.ConverterUtils.DataSource;

public class J48Check {
  public static void main(String[] args) throws Exception {
    Instances train = DataSource.read(args[0]);
    Instances test = DataSource.read(args[1]);
    train.setClassIndex(train.numAttributes() - 1);
    test.setClassIndex(test.numAttributes() - 1);
    String[] opts = new String[args.length - 2];
    System.arraycopy(args, 2, opts, 0, opts.length);
    int repeats = 1;
    String r = Utils.getOption("repeats", opts);
    if (r.length() > 0) repeats = Integer.parseInt(r);
    J48 j48 = null;
    long first = 0, best = Long.MAX_VALUE;
    for (int k = 0; k < repeats; k++) {
      J48 m = new J48();
      m.setOptions(opts.clone());
      long t0 = System.nanoTime();
      m.buildClassifier(train);
      long dt = System.nanoTime() - t0;
      if (k == 0) { first = dt; j48 = m; }
      best = Math.min(best, dt);
    }
    System.out.println("OPTIONS " + Utils.joinOptions(j48.getOptions()));
    System.out.println("BUILD_NS_FIRST " + first);
    System.out.println("BUILD_NS_BEST " + best);
    System.out.println("LEAVES " + (int) j48.measureNumLeaves());
    System.out.println("SIZE " + (int) j48.measureTreeSize());
    System.out.println("TREE_BEGIN");
    System.out.println(j48.toString());
    System.out.println("TREE_END");
    for (int i = 0; i < test.numInstances(); i++) {
      double[] d = j48.distributionForInstance(test.instance(i));
      StringBuilder sb = new StringBuilder("DIST");
      for (double v : d) sb.append(' ').append(Double.toString(v));
      System.out.println(sb);
    }
  }
}
